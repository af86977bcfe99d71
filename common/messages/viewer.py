"""What the operator did in the viewer, for the record."""

from __future__ import annotations

from drivesim.common.messages.base import JsonValue, Message, doc, message_type


@message_type
class OperatorAction(Message):
    """One control the operator used in the viewer (a button or a choice), and how it ended.

    The control itself goes on the bus as an ordinary control query; this message says who asked
    from where, when, and what the service answered."""

    action: str = doc("the viewer's name for it: arm, park, estop, reset, use, experiment_start, ...")
    service: str = doc("service the control query went to, e.g. 'platform'")
    instance: str = doc("instance it went to, e.g. 'main'")
    op: str = doc("control operation asked for, e.g. 'disarm'")
    args: dict[str, JsonValue] = doc("operation arguments", default_factory=dict)
    client: str = doc("which page asked: 'operator/<client id>', or 'bus' for the viewer's own control op")
    requested_ns: int = doc("wall clock when the operator asked, ns since the Unix epoch")
    ok: bool = doc("the service applied it")
    answered: bool = doc("the service answered (false: nothing answered within the timeout)")
    error: str = doc("why not, when ok is false", default="")

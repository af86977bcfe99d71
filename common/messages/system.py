"""Messages every service shares: status, parameter changes, control requests and replies."""

from __future__ import annotations

import enum

from drivesim.common.messages.base import JsonValue, Message, doc, message_type


class Lifecycle(enum.Enum):
    STARTING = "starting"
    RUNNING = "running"
    STOPPING = "stopping"


@message_type
class Status(Message):
    """A service instance's health, answered by its status queryable."""

    service: str = doc("service name, e.g. 'physics'")
    instance: str = doc("instance name, e.g. 'main'")
    version: str = doc("drivesim software version")
    schema_hash: str = doc("hash over the JSON Schemas of every message type this build speaks")
    lifecycle: Lifecycle = doc("starting, running or stopping")
    host: str = doc("host name the instance runs on")
    pid: int = doc("operating-system process id")
    uptime_s: float = doc("seconds since the instance started")
    rates_hz: dict[str, float] = doc("measured publish/receive rate per topic, Hz")
    counters: dict[str, int] = doc("event counters: messages, drops, decode errors, late frames, ...")
    last_error: str = doc("the most recent error, '' if none")
    detail: dict[str, JsonValue] = doc("service-specific figures", default_factory=dict)


@message_type
class ParamChange(Message):
    """An accepted parameter change, published on the recorded params key."""

    service: str = doc("service name")
    instance: str = doc("instance name")
    changed: dict[str, JsonValue] = doc("the parameters that changed, with their new values")
    params: dict[str, JsonValue] = doc("every parameter after the change")
    source: str = doc("who asked: 'config', 'bus' or a tool name")


@message_type
class ControlRequest(Message):
    """A request to a service's control queryable, e.g. ``params.set``."""

    op: str = doc("operation, e.g. 'params.get', 'params.set', 'reset'")
    args: dict[str, JsonValue] = doc("operation arguments", default_factory=dict)
    origin: str = doc("who asks (tool or service name), for the record", default="")


@message_type
class ControlReply(Message):
    """The answer to a :class:`ControlRequest`."""

    ok: bool = doc("true when the operation was applied")
    error: str = doc("why not, when ok is false", default="")
    result: dict[str, JsonValue] = doc("operation result", default_factory=dict)

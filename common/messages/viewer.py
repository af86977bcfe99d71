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


@message_type
class XrFrames(Message):
    """The driver page's immersive (WebXR) frames since the last batch, one entry per XR frame.

    For each frame the headset displayed: which physics frame it drew, the newest the page had
    when the frame began, when it was to be displayed, and the seat pose the page used for
    motion compensation; with the compensation setting, so a recording says what the
    participant saw during tilt. ``frame`` (header) is the newest physics frame drawn in the
    batch."""

    client: int = doc("which driver page (the viewer's id of its socket)")
    compensation: str = doc("motion compensation the page used: 'off' (tracking moves with the seat) or 'on'")
    pivot_from_eye: list[float] = doc(
        "the platform's rotation centre relative to the driver's eyes at the neutral pose, body frame "
        "(x forward, y left, z up), m"
    )
    frame_rate_hz: float = doc("the headset's nominal frame rate the page asked for (0: unknown)")
    xr_frame: list[int] = doc("the page's XR frame counter, from 0 at the session's start")
    display_ns: list[int] = doc("wall clock the frame was to reach the display (predictedDisplayTime), ns")
    drawn: list[int] = doc("physics frame drawn (-1: none, the page had no vehicle state yet)")
    newest: list[int] = doc("newest physics frame the page had when the frame began")
    predicted_ms: list[float] = doc("how far ahead of the drawn state's time its pose was predicted, ms")
    views: list[int] = doc("views drawn (2 for a stereo headset)")
    seat_frame: list[int] = doc(
        "command_frame of the newest platform state the page had (its delivered pose is the one taken out "
        "when compensation is 'on'); -1: none"
    )
    seat_pitch: list[float] = doc("that state's delivered pitch, rad")
    seat_roll: list[float] = doc("that state's delivered roll, rad")

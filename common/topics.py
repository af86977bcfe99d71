"""The topic registry: every Zenoh key drivesim uses, in one table.

Keys are relative to the rig prefix ``drivesim/<rig>/``. A key may hold ``{service}`` and
``{instance}`` placeholders. Code (publishers, subscribers, queryables), the recorder, the
access-control generator, the docs and the tests all read this table; nothing else names a key.
"""

from __future__ import annotations

import enum
import re
from dataclasses import dataclass

from drivesim.common.messages import (
    ControlReply,
    ControlRequest,
    Controls,
    EngagedHeartbeat,
    ExperimentState,
    Message,
    OperatorAction,
    ParamChange,
    PhysicsEvent,
    PlatformCommand,
    PlatformEvent,
    PlatformState,
    RecorderEvent,
    SsqRecord,
    Status,
    TelemetryPackets,
    VehicleState,
    WheelFeedback,
    XrFrames,
)

ROOT = "drivesim"
# The simulator's frame rate (the study's headset ran at 90 Hz): the rate of the frame-path keys
# below and the default of physics' rate_hz, the platform's frame_rate_hz and telemetry's rate_hz.
FRAME_RATE_HZ = 90.0
DEFAULT_RIG = "default"
_NAME_RE = re.compile(r"^[A-Za-z0-9_\-]+$")


class Kind(enum.Enum):
    PUB = "pub"  # put/subscribe
    QUERY = "query"  # a queryable answering requests
    LIVELINESS = "liveliness"  # liveliness tokens


class Priority(enum.Enum):
    # Names match zenoh.Priority; kept here so the registry does not import zenoh.
    REAL_TIME = "REAL_TIME"
    INTERACTIVE_HIGH = "INTERACTIVE_HIGH"
    INTERACTIVE_LOW = "INTERACTIVE_LOW"
    DATA_HIGH = "DATA_HIGH"
    DATA = "DATA"
    DATA_LOW = "DATA_LOW"
    BACKGROUND = "BACKGROUND"


class Congestion(enum.Enum):
    DROP = "DROP"  # freshness matters more than completeness
    BLOCK = "BLOCK"  # must not be lost (recorded streams)


@dataclass(frozen=True)
class Qos:
    priority: Priority = Priority.DATA
    congestion: Congestion = Congestion.BLOCK
    express: bool = False


@dataclass(frozen=True)
class Topic:
    name: str  # short handle used in code, e.g. "vehicle_state"
    key: str  # relative key template, e.g. "cueing/{instance}/command"
    msg_type: type[Message] | None  # payload type; for a queryable, the reply type; None for liveliness
    kind: Kind
    rate_hz: float | None  # expected rate; None = on change / on demand (an event key)
    qos: Qos
    recorded: bool
    publishers: tuple[str, ...]  # services that put on it (or serve it, for queryables)
    # Services whose cores read it (or query it); "*" = anyone. The recorder and the Foxglove
    # bridge read every key raw: the recorder is named only on a key no service reads (tests/
    # test_topics.py checks this column, and the publishers, against each core's declarations).
    subscribers: tuple[str, ...]
    doc: str
    request_type: type[Message] | None = None  # for queryables: the request payload
    # Besides every 1/rate_hz, also at once on a change: rate_hz is then the least rate.
    also_on_change: bool = False

    @property
    def placeholders(self) -> tuple[str, ...]:
        return tuple(re.findall(r"{(\w+)}", self.key))

    def key_for(self, rig: str, **values: str) -> str:
        """The absolute key for concrete placeholder values."""
        check_name(rig, "rig")
        missing = [p for p in self.placeholders if p not in values]
        if missing:
            raise ValueError(f"topic {self.name} needs {', '.join(missing)}")
        for k, v in values.items():
            check_name(v, k)
        return f"{ROOT}/{rig}/" + self.key.format(**values)

    def pattern(self, rig: str, **values: str) -> str:
        """A key expression matching every instance (unset placeholders become '*')."""
        filled = {p: values.get(p, "*") for p in self.placeholders}
        return f"{ROOT}/{rig}/" + self.key.format(**filled)

    def match(self, rig: str, key: str) -> dict[str, str] | None:
        """If ``key`` is an instance of this topic, its placeholder values; else None."""
        prefix = f"{ROOT}/{rig}/"
        if not key.startswith(prefix):
            return None
        regex = "^" + re.sub(r"\\{(\w+)\\}", r"(?P<\1>[^/]+)", re.escape(self.key)) + "$"
        m = re.match(regex, key[len(prefix) :])
        return m.groupdict() if m else None


def check_name(value: str, what: str) -> str:
    """Rig, service and instance names are one key chunk: letters, digits, '-' and '_'."""
    if not isinstance(value, str) or not _NAME_RE.match(value):
        raise ValueError(f"{what} name {value!r} must be letters, digits, '-' or '_'")
    return value


def rig_prefix(rig: str) -> str:
    return f"{ROOT}/{check_name(rig, 'rig')}"


_FRAME = Qos(Priority.INTERACTIVE_LOW, Congestion.BLOCK, express=True)
# Setpoints are recorded, and a recording must not lose them (DROP lost bursts under load in the
# recording benchmark), so they block like every recorded key; nothing blocking may sit on
# REAL_TIME, so they take the highest priority below it. Freshness is the platform's job: it
# keeps only the newest frame of each instance and refuses stale ones.
_SETPOINT = Qos(Priority.INTERACTIVE_HIGH, Congestion.BLOCK, express=True)
_INPUT = Qos(Priority.INTERACTIVE_HIGH, Congestion.BLOCK, express=True)
_RECORD = Qos(Priority.DATA, Congestion.BLOCK, express=False)
_STATE = Qos(Priority.DATA_HIGH, Congestion.BLOCK, express=True)
_QUERY = Qos(Priority.DATA, Congestion.BLOCK, express=False)

TOPICS: tuple[Topic, ...] = (
    Topic(
        "controls", "input/controls", Controls, Kind.PUB, FRAME_RATE_HZ, _INPUT, True,
        ("input",), ("physics", "viewer"),
        "Driver controls, raw and filtered; latest value wins.",
    ),
    Topic(
        "wheel_feedback", "input/feedback", WheelFeedback, Kind.PUB, 30.0, _STATE, True,
        ("input",), ("recorder",),
        "Vibration requested from the wheel (frequency and magnitude from speed).",
    ),
    Topic(
        "vehicle_state", "physics/state", VehicleState, Kind.PUB, FRAME_RATE_HZ, _FRAME, True,
        ("physics", "telemetry"), ("cueing", "platform", "input", "experiment", "viewer", "lsl"),
        "Vehicle state, one per physics frame: the frame clock of the simulator (physics, or a telemetry source).",
    ),
    Topic(
        "physics_events", "physics/events", PhysicsEvent, Kind.PUB, None, _RECORD, True,
        ("physics", "telemetry"), ("experiment", "viewer", "lsl"),
        "Lap completed, crash, reset, hold and release.",
    ),
    Topic(
        "telemetry_raw", "telemetry/raw", TelemetryPackets, Kind.PUB, None, _RECORD, True,
        ("telemetry",), ("recorder",),
        "A telemetry source's raw datagrams and arrival times (optional), to re-run a session through a newer parser.",
    ),
    Topic(
        "platform_command", "cueing/{instance}/command", PlatformCommand, Kind.PUB, FRAME_RATE_HZ, _SETPOINT, True,
        ("cueing",), ("platform",),
        "Platform pose command from one cueing instance, one per physics frame.",
    ),
    Topic(
        "platform_state", "platform/state", PlatformState, Kind.PUB, FRAME_RATE_HZ, _STATE, True,
        ("platform",), ("cueing", "experiment", "viewer", "lsl"),
        "Commanded, limited and delivered pose, motor targets and feedback, mode, faults.",
    ),
    Topic(
        "platform_events", "platform/events", PlatformEvent, Kind.PUB, None, _RECORD, True,
        ("platform",), ("experiment", "viewer", "lsl"),
        "Platform mode transitions with reason codes, and faults.",
    ),
    Topic(
        "engaged_heartbeat", "experiment/{instance}/engaged", EngagedHeartbeat, Kind.PUB, 10.0, _STATE, True,
        ("experiment",), ("platform",),
        "The supervisor's engaged heartbeat (R13): should the seat be moving now; 10 Hz and at once on a change.",
        also_on_change=True,
    ),
    Topic(
        "recorder_events", "recorder/events", RecorderEvent, Kind.PUB, None, _RECORD, True,
        ("recorder",), ("recorder",),
        "Recording files started, split and closed, and write faults (disk full, unwritable).",
    ),
    Topic(
        "experiment_state", "experiment/state", ExperimentState, Kind.PUB, 1.0, _RECORD, True,
        ("experiment",), ("viewer", "lsl"),
        "The session's protocol step, lap, exposure time and what the operator is asked for; on change and 1 Hz.",
        also_on_change=True,
    ),
    Topic(
        "experiment_ssq", "experiment/ssq", SsqRecord, Kind.PUB, None, _RECORD, True,
        ("experiment",), ("lsl",),
        "Each completed SSQ administration: raw answers, subscale and total scores, lap and crash context.",
    ),
    Topic(
        "operator_actions", "viewer/actions", OperatorAction, Kind.PUB, None, _RECORD, True,
        ("viewer",), ("recorder",),
        "Each control the operator used in the viewer (arm, park, e-stop, cueing choice, experiment) and its outcome.",
    ),
    Topic(
        "xr_frames", "viewer/xr_frames", XrFrames, Kind.PUB, 30.0, _RECORD, True,
        ("viewer",), ("recorder",),
        "The headset's frames: physics frame drawn, its age at display, the seat pose used, compensation setting.",
    ),
    Topic(
        "params", "params/{service}/{instance}", ParamChange, Kind.PUB, None, _RECORD, True,
        ("*",), ("recorder",),
        "Every accepted parameter change of a service instance.",
    ),
    Topic(
        "status", "status/{service}/{instance}", Status, Kind.QUERY, None, _QUERY, False,
        ("*",), ("*",),
        "Queryable: a service instance's status (version, uptime, rates, counters, last error).",
    ),
    Topic(
        "control", "control/{service}/{instance}", ControlReply, Kind.QUERY, None, _QUERY, False,
        # The viewer asks on behalf of its operator page (every action there needs the operator
        # token, and beyond loopback HTTPS): without it a secured rig's ARM and RESET buttons failed.
        ("*",), ("experiment", "operator", "viewer"),
        "Queryable: control operations (params.get, params.set, and per-service operations).",
        request_type=ControlRequest,
    ),
    Topic(
        "alive", "alive/{service}/{instance}", None, Kind.LIVELINESS, None, _QUERY, False,
        ("*",), ("*",),
        "Liveliness token of each running service instance.",
    ),
)  # fmt: skip

BY_NAME: dict[str, Topic] = {t.name: t for t in TOPICS}


# A periodic key whose measured rate is more than this fraction off its rate_hz (below it, for an
# also_on_change key) is shown as off by `drivesim status`.
RATE_TOLERANCE = 0.2
RATE_WINDOW_NS = 2_000_000_000  # the rate meters' window; at least five periods of a slow key


def rate_window_ns(t: Topic) -> int:
    """Over how long a key's rate is measured: at least five of its periods, so the lateness of
    the first and last message in the window (up to a third of a period) stays within the
    tolerance for a 1 Hz key too."""
    if t.rate_hz is None:
        return RATE_WINDOW_NS
    return max(RATE_WINDOW_NS, round(5e9 / t.rate_hz))


def rate_off(t: Topic, measured_hz: float) -> bool:
    """Whether ``measured_hz`` is off the key's declared rate; never for an event key."""
    if t.rate_hz is None:
        return False
    if measured_hz < t.rate_hz * (1.0 - RATE_TOLERANCE):
        return True
    return not t.also_on_change and measured_hz > t.rate_hz * (1.0 + RATE_TOLERANCE)


def topic(name: str) -> Topic:
    try:
        return BY_NAME[name]
    except KeyError:
        raise KeyError(f"no topic named {name!r}; known: {', '.join(BY_NAME)}") from None


def find(rig: str, key: str) -> Topic | None:
    """The registry entry a concrete key belongs to, if any."""
    for t in TOPICS:
        if t.match(rig, key) is not None:
            return t
    return None

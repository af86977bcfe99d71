"""The services' real cores in lockstep on a :class:`ManualClock`, without Zenoh.

Two uses:

- :func:`record_session` runs the whole stack closed-loop (scripted input → physics → cueing →
  platform, the platform's state fed back to cueing) and returns every message the cores
  published, stamped as their shells would stamp them (per-key ``seq``, ``stamp_ns`` from the
  clock). That is how the reference recording is made.
- ``replay_*``: each service on its own, fed only the recorded messages it subscribes to, at
  their recorded receive times; returns what it publishes, to compare with the recording.

The platform side is :class:`PlatformService` (source selection, the safety core
:class:`SafetyController` with the envelope, state messages) with its serial port replaced by
:class:`PlantLink`, an ideal SMC3 controller simulated on the same clock (motors follow the sent
targets at a fixed speed; read-back, status and version queries are answered at once). The plant
is deterministic, so it is part of the replay, not of the recording: the platform's recorded
inputs are the cueing commands, the vehicle states and the operator's ``arm`` (its time is in the
``drivesim.replay`` metadata).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from drivesim.common.bus import Received
from drivesim.common.clock import ManualClock
from drivesim.common.messages import Message, ParamChange, decode, encode
from drivesim.common.runtime import Core, Inbox
from drivesim.common.topics import Topic, find, topic
from drivesim.services.cueing.service import CueingParams, CueingService
from drivesim.services.input.service import InputParams, InputService
from drivesim.services.physics.service import PhysicsParams, PhysicsService
from drivesim.services.platform import smc3
from drivesim.services.platform.kinematics import NEUTRAL, KinematicsConfig, pose_to_counts
from drivesim.services.platform.serial_link import SerialLink
from drivesim.services.platform.service import PlatformParams, PlatformService

RIG = "reference"
WALL_OFFSET_NS = 1_700_000_000_000_000_000  # ManualClock's wall clock = monotonic + this
NS_PER_S = 1_000_000_000

# The services of the reference session, as "service/instance" (the recorder's naming in the
# drivesim.params metadata), with the parameters set on top of each service's defaults.
SESSION_PARAMS: dict[str, dict[str, Any]] = {
    "input/main": {
        "backend": "scripted",
        # Speed up to 27 m/s, slow to 16 m/s, then up again: pitch cues both ways.
        "script_speed_at_distance": [0.0, 220.0, 300.0, 420.0],
        "script_speeds": [27.0, 27.0, 16.0, 30.0],
        "script_steering_noise_deg": 2.0,  # a less than perfect driver: roll and yaw cues
        "script_noise_time_constant_s": 0.4,
        "script_seed": 11,
    },
    "physics/main": {"lockstep": True},
    "cueing/study": {"algorithm": "study"},
    "platform/main": {"active": "study"},
}
DURATION_S = 24.0
ARM_S = 1.0  # the operator arms the platform (its feedback and firmware version are in by then)

PARAMS_TYPES: dict[str, type[Any]] = {
    "input": InputParams,
    "physics": PhysicsParams,
    "cueing": CueingParams,
    "platform": PlatformParams,
}


def key_of(name: str, **values: str) -> str:
    return topic(name).key_for(RIG, **values)


CONTROLS = key_of("controls")
VEHICLE_STATE = key_of("vehicle_state")
PHYSICS_EVENTS = key_of("physics_events")
COMMAND = key_of("platform_command", instance="study")
PLATFORM_STATE = key_of("platform_state")
PLATFORM_EVENTS = key_of("platform_events")
WHEEL_FEEDBACK = key_of("wheel_feedback")


@functools.cache
def _topic_of(key: str) -> Topic:
    t = find(RIG, key)
    if t is None or t.msg_type is None:
        raise LookupError(f"{key} is not a registry key with a message type")
    return t


@dataclass(frozen=True)
class Record:
    """One message as the recorder keeps it: key, receive time, publish time, msgpack payload."""

    key: str
    log_ns: int  # wall clock at receipt (ns since the Unix epoch)
    publish_ns: int
    payload: bytes

    @property
    def topic(self) -> Topic:
        return _topic_of(self.key)

    def message(self) -> Message:
        """The decoded message (decoded once; cores only read their inputs)."""
        return self._message

    @functools.cached_property
    def _message(self) -> Message:
        msg_type = self.topic.msg_type
        assert msg_type is not None
        return decode(msg_type, self.payload, self.key)

    def received(self) -> Received[Any]:
        """What a subscriber's inbox holds for it (receive time on the monotonic clock)."""
        return Received(self.message(), self.key, self.log_ns - WALL_OFFSET_NS, self.publish_ns)


@dataclass
class Outlet:
    """A core's publishers: output name → key; stamps ``seq`` and ``stamp_ns`` as ``Publisher.put``."""

    core: Core
    clock: ManualClock
    keys: dict[str, str] = field(init=False)
    seq: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.keys = {name: key_of(o.topic, **o.values) for name, o in self.core.outputs().items()}

    def publish(self, outputs: Iterable[tuple[str, Message]]) -> list[tuple[Record, Message]]:
        out = []
        for name, msg in outputs:
            key = self.keys[name]
            msg.seq = self.seq.get(key, 0)
            self.seq[key] = msg.seq + 1
            msg.stamp_ns = self.clock.wall_ns()
            out.append((Record(key, self.clock.wall_ns(), msg.stamp_ns, encode(msg)), msg))
        return out


def full_params(params: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Every parameter of every service (defaults filled in), as ``params.get`` answers."""
    out = {}
    for name, table in params.items():
        service = name.split("/", 1)[0]
        out[name] = PARAMS_TYPES[service].from_mapping(table, where=f"services.{service}").as_dict()
    return out


def build(
    name: str, params: Mapping[str, Mapping[str, Any]], clock: ManualClock, overrides: Mapping[str, Any] | None = None
) -> Core:
    """The core of ``name`` ("service/instance") from its recorded parameters plus ``overrides``."""
    service, instance = name.split("/", 1)
    table = {**params[name], **(overrides or {})}
    p = PARAMS_TYPES[service].from_mapping(table, where=f"services.{service}")
    core: Core
    if service == "input":
        core = InputService(p, instance)
    elif service == "physics":
        core = PhysicsService(p, instance)
    elif service == "cueing":
        core = CueingService(p, instance)
    else:
        # The port, its claim and the clock handed in; no e-stop signal handler in this process.
        assert isinstance(p, PlatformParams)
        link = PlantLink(clock, p.safety_config().kinematics)
        core = PlatformService(p, instance, link=link, claim=UnclaimedPort(), clock=clock, estop_signal=None)
    core.clock = clock
    return core


class UnclaimedPort:
    """The replay's port was never held by a process that died (and leaves no claim file)."""

    def orphaned_by(self) -> int | None:
        return None

    def claim(self) -> None:
        pass

    def release(self) -> None:
        pass


def start(core: Core, now_ns: int) -> list[tuple[str, Message]]:
    return core.start(now_ns)


# ----------------------------------------------------------------------------- the plant


class PlantLink(SerialLink):
    """An ideal SMC3 controller behind the platform's serial link, on the replay's clock.

    Motors move towards their last target at ``speed`` counts/s from the kinematics' neutral pose;
    every feedback poll is answered with the positions at the time of the poll, status polls with
    "enabled", the version query with the expected firmware version. Replies are read by the
    platform's next tick, as from a real port.
    """

    def __init__(self, clock: ManualClock, kinematics: KinematicsConfig, speed: float = 1200.0) -> None:
        super().__init__("plant", clock=lambda: clock.now_ns() / NS_PER_S)
        self.manual_clock = clock
        self.speed = speed
        self.channels = [m.channel for m in kinematics.motors]
        start = pose_to_counts(NEUTRAL, kinematics)
        self.positions = {c: float(n) for c, n in zip(self.channels, start, strict=True)}
        self.targets = {c: int(n) for c, n in zip(self.channels, start, strict=True)}
        self._connected = False
        self._last_ns = clock.now_ns()
        self._replies = bytearray()

    @property
    def is_open(self) -> bool:
        return self._connected

    def open(self) -> bool:
        self._connected = True
        self.fault = None
        self.opens += 1
        return True

    def reconnect(self) -> bool:
        return self._connected or self.open()

    def close(self) -> None:
        self._connected = False

    def _advance(self) -> None:
        now = self.manual_clock.now_ns()
        if now == self._last_ns:
            return  # no time has passed: a move of at most 0 counts leaves every position as it is
        step = self.speed * (now - self._last_ns) / NS_PER_S
        self._last_ns = now
        positions, targets = self.positions, self.targets
        for c in self.channels:
            error = targets[c] - positions[c]
            # max(-step, min(step, error)), written out (the plant runs at every platform tick)
            positions[c] += step if error >= step else (-step if error <= -step else error)

    def write(self, data: bytes) -> bool:
        self._advance()
        for channel, count in smc3.decode_targets(data):
            self.targets[channel] = count
        if smc3.FEEDBACK_POLL in data:
            for motor, c in enumerate("ABC", start=1):
                self._replies += smc3.encode_position_reply(motor, round(self.positions[c]), self.targets[c])
        if smc3.STATUS_POLL in data:
            for motor in (1, 2, 3):
                self._replies += smc3.encode_status_reply(motor, 1, 0, 0)
        if smc3.VERSION_QUERY in data:
            self._replies += smc3.encode_frame("v", 0, smc3.EXPECTED_VERSION)
        self.bytes_written += len(data)
        return True

    def read(self, max_bytes: int = 4096) -> bytes:
        self._advance()
        data = bytes(self._replies[:max_bytes])
        del self._replies[:max_bytes]
        self.bytes_read += len(data)
        return data


# ----------------------------------------------------------------------------- recording


def record_session(
    params: Mapping[str, Mapping[str, Any]] = SESSION_PARAMS,
    duration_s: float = DURATION_S,
    arm_s: float = ARM_S,
) -> list[Record]:
    """Run the whole stack closed-loop in lockstep; every published message, in publication order."""
    clock = ManualClock(0, WALL_OFFSET_NS)
    tables = full_params(params)
    inp, phys = build("input/main", tables, clock), build("physics/main", tables, clock)
    cue, plat = build("cueing/study", tables, clock), build("platform/main", tables, clock)
    assert isinstance(phys, PhysicsService) and isinstance(plat, PlatformService)
    cores = (inp, phys, cue, plat)
    outlets = {id(c): Outlet(c, clock) for c in cores}
    inboxes = {id(c): Inbox() for c in cores}
    records: list[Record] = []

    def publish(core: Core, outputs: list[tuple[str, Message]]) -> None:
        for record, msg in outlets[id(core)].publish(outputs):
            records.append(record)
            received = Received(msg, record.key, clock.now_ns(), record.publish_ns)
            if record.key == VEHICLE_STATE:
                for c, name in ((cue, "state"), (plat, "vehicle"), (inp, "state")):
                    inboxes[id(c)].put_latest(name, received)
            elif record.key == CONTROLS:
                inboxes[id(phys)].put_latest("controls", received)
            elif record.key == COMMAND:
                inboxes[id(plat)].put_queued("commands", [received])
            elif record.key == PLATFORM_STATE:
                inboxes[id(cue)].put_latest("platform", received)

    def step(core: Core) -> None:
        inbox = inboxes[id(core)]
        outputs = core.step(clock.now_ns(), inbox)
        inbox.clear_step()
        publish(core, outputs)

    # What each shell publishes first: its parameters, then the core's start messages.
    for name in ("input/main", "physics/main", "cueing/study", "platform/main"):
        service, instance = name.split("/")
        msg = ParamChange(
            service=service, instance=instance, changed=tables[name], params=tables[name], source="config"
        )
        key = key_of("params", service=service, instance=instance)
        records.append(Record(key, clock.wall_ns(), clock.wall_ns(), encode(_stamped(msg, clock))))
    for core in cores:
        publish(core, start(core, clock.now_ns()))

    frame_ns = round(NS_PER_S / phys.p.rate_hz)
    frames = round(duration_s * phys.p.rate_hz)
    arm_ns: int | None = round(arm_s * NS_PER_S)
    k = 0
    while k < frames:
        frame_at = k * frame_ns
        wake = plat.next_wakeup_ns(clock.now_ns())
        now = min(frame_at, wake if wake is not None else frame_at, arm_ns if arm_ns is not None else frame_at)
        clock.set(now)
        if arm_ns is not None and now >= arm_ns:  # a control runs between steps, before them
            plat.control("arm", {}, now)  # raises ControlError if the platform refuses
            publish(plat, plat.take_outputs())
            arm_ns = None
            continue
        if now == frame_at:
            step(phys)  # takes the newest controls
            phys.control("step", {"n": 1}, now)
            publish(phys, phys.take_outputs())
            step(cue)  # triggered by the state
            if inboxes[id(plat)].queued("commands") or (wake is not None and wake <= now):
                step(plat)  # triggered by the command
            step(inp)  # triggered by the state; its controls drive the next frame
            k += 1
        else:
            step(plat)  # its own tick: watchdog, soft start, feedback polls
    return records


def _stamped(msg: Message, clock: ManualClock) -> Message:
    msg.stamp_ns = clock.wall_ns()
    return msg


# ----------------------------------------------------------------------------- replay

Overrides = Mapping[str, Mapping[str, Any]]


def _replay_triggered(
    name: str,
    records: list[Record],
    params: Mapping[str, Mapping[str, Any]],
    overrides: Overrides | None,
    routes: Mapping[str, str | None],
    trigger: str,
    after_step: Callable[[Core, int], list[tuple[str, Message]]] | None = None,
) -> list[Record]:
    """Replay a core whose every step is triggered by one recorded key (``trigger``).

    ``routes``: recorded key → the core's input it lands in (None: only the step's time).
    """
    clock = ManualClock(0, WALL_OFFSET_NS)
    core = build(name, params, clock, (overrides or {}).get(name))
    outlet, inbox = Outlet(core, clock), Inbox()
    out = [r for r, _ in outlet.publish(start(core, 0))]
    for rec in records:
        if rec.key not in routes:
            continue
        name_in = routes[rec.key]
        if name_in is not None:
            inbox.put_latest(name_in, rec.received())
        if rec.key == trigger:
            now = rec.log_ns - WALL_OFFSET_NS
            clock.set(now)
            outputs = core.step(now, inbox)
            inbox.clear_step()
            if after_step is not None:
                outputs += after_step(core, now)
            out += [r for r, _ in outlet.publish(outputs)]
    return out


def _physics_frame(core: Core, now: int) -> list[tuple[str, Message]]:
    core.control("step", {"n": 1}, now)  # lockstep: one frame per recorded state
    return core.take_outputs()


def replay_physics(
    records: list[Record], params: Mapping[str, Mapping[str, Any]], overrides: Overrides | None = None
) -> list[Record]:
    """Physics fed the recorded controls; one lockstep frame at each recorded state's time."""
    routes: dict[str, str | None] = {CONTROLS: "controls", VEHICLE_STATE: None}
    return _replay_triggered("physics/main", records, params, overrides, routes, VEHICLE_STATE, _physics_frame)


def replay_cueing(
    records: list[Record], params: Mapping[str, Mapping[str, Any]], overrides: Overrides | None = None
) -> list[Record]:
    """Cueing fed the recorded vehicle states (its trigger) and platform states."""
    routes: dict[str, str | None] = {VEHICLE_STATE: "state", PLATFORM_STATE: "platform"}
    return _replay_triggered("cueing/study", records, params, overrides, routes, VEHICLE_STATE)


def replay_input(
    records: list[Record], params: Mapping[str, Mapping[str, Any]], overrides: Overrides | None = None
) -> list[Record]:
    """The scripted driver fed the recorded vehicle states."""
    routes: dict[str, str | None] = {VEHICLE_STATE: "state"}
    return _replay_triggered("input/main", records, params, overrides, routes, VEHICLE_STATE)


def replay_platform(
    records: list[Record],
    params: Mapping[str, Mapping[str, Any]],
    arm_ns: int,
    overrides: Overrides | None = None,
) -> list[Record]:
    """The platform fed the recorded commands (its trigger) and vehicle states, ticking on its own
    deadlines in between, armed at ``arm_ns`` as in the session; the plant closes the loop."""
    clock = ManualClock(0, WALL_OFFSET_NS)
    core = build("platform/main", params, clock, (overrides or {}).get("platform/main"))
    outlet, inbox = Outlet(core, clock), Inbox()
    out = [r for r, _ in outlet.publish(start(core, 0))]
    inputs = [r for r in records if r.key in (COMMAND, VEHICLE_STATE)]
    pending_arm: int | None = arm_ns
    i = 0
    while i < len(inputs):
        arrival = inputs[i].log_ns - WALL_OFFSET_NS
        wake = core.next_wakeup_ns(clock.now_ns())
        now = min(arrival, wake if wake is not None else arrival, pending_arm if pending_arm is not None else arrival)
        clock.set(now)
        if pending_arm is not None and now >= pending_arm:
            core.control("arm", {}, now)
            out += [r for r, _ in outlet.publish(core.take_outputs())]
            pending_arm = None
            continue
        triggered = False
        while i < len(inputs) and inputs[i].log_ns - WALL_OFFSET_NS == now:
            rec = inputs[i]
            if rec.key == COMMAND:
                inbox.put_queued("commands", [rec.received()])
                triggered = True
            else:
                inbox.put_latest("vehicle", rec.received())
            i += 1
        if triggered or (wake is not None and wake <= now):
            outputs = core.step(now, inbox)
            inbox.clear_step()
            out += [r for r, _ in outlet.publish(outputs)]
    return out

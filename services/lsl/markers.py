"""What the rig's bus says, as Lab Streaming Layer samples. Pure: no pylsl, no clock.

Markers (one string each, the XDF convention: stream type ``Markers``) come from the experiment
and platform events on the bus:

- ``session start <id> participant <code> protocol <name>`` / ``session end <id> finished|aborted``
  (``experiment/state``: the session id appears; the kind turns finished or aborted);
- ``lap start <n>`` (``experiment/state``: a drive step with a new trial) and
  ``lap end <n> time <s>`` (``physics/events`` kind lap);
- ``crash lap <n>`` (``physics/events`` kind crash);
- ``ssq <n> <label> total <score>`` (``experiment/ssq``);
- ``fms <rating> lap <n>`` (``experiment/state``: a new rating; the state carries only the latest
  rating, so the same value given twice in a row without being asked for shows once);
- ``platform <from> -> <to> <reason>`` (``platform/events``).

Each marker keeps the wall-clock stamp of the message it came from (its publisher's), so the shell
puts it on LSL's clock at the moment it happened, not when it arrived.
"""

from __future__ import annotations

from dataclasses import dataclass

from drivesim.common.messages import (
    ExperimentPhaseKind,
    ExperimentState,
    PhysicsEvent,
    PhysicsEventKind,
    PlatformEvent,
    PlatformState,
    SsqRecord,
    VehicleState,
)


@dataclass(frozen=True)
class Marker:
    text: str
    stamp_ns: int  # wall clock of the event, ns since the Unix epoch


_ENDED = (ExperimentPhaseKind.FINISHED, ExperimentPhaseKind.ABORTED)


class Markers:
    """Turns the session's messages into markers, remembering what it has already said."""

    def __init__(self) -> None:
        self.session = ""
        self.kind: ExperimentPhaseKind | None = None
        self.trial = 0
        self.fms = -1
        self.ended = False

    def experiment_state(self, st: ExperimentState) -> list[Marker]:
        out: list[str] = []
        if st.session and st.session != self.session:
            self.session, self.trial, self.fms, self.ended = st.session, 0, -1, False
            out.append(f"session start {st.session} participant {st.participant} protocol {st.protocol}")
        if st.kind is ExperimentPhaseKind.DRIVE and st.trial and (self.kind is not st.kind or st.trial != self.trial):
            out.append(f"lap start {st.trial}")
        if st.fms >= 0 and st.fms != self.fms:
            out.append(f"fms {st.fms} lap {st.trial}")
        if st.session and st.kind in _ENDED and not self.ended:
            self.ended = True
            out.append(f"session end {st.session} {st.kind.value}")
        self.kind, self.fms = st.kind, st.fms
        if st.trial:
            self.trial = st.trial
        return [Marker(text, st.stamp_ns) for text in out]

    def physics_event(self, ev: PhysicsEvent) -> list[Marker]:
        if ev.kind is PhysicsEventKind.LAP:
            return [Marker(f"lap end {ev.lap} time {ev.lap_time:.3f}", ev.stamp_ns)]
        if ev.kind is PhysicsEventKind.CRASH:
            return [Marker(f"crash lap {ev.lap + 1}", ev.stamp_ns)]
        return []

    def ssq(self, rec: SsqRecord) -> list[Marker]:
        return [Marker(f"ssq {rec.administration} {rec.label} total {rec.total:.2f}", rec.stamp_ns)]

    def platform_event(self, ev: PlatformEvent) -> list[Marker]:
        if ev.from_mode is ev.to_mode:
            return []  # a fault report, not a mode change
        return [Marker(f"platform {ev.from_mode.value} -> {ev.to_mode.value} {ev.reason}", ev.stamp_ns)]


# The state stream: one sample per vehicle state, with the seat's delivered pose at that moment.
STATE_CHANNELS: tuple[tuple[str, str], ...] = (
    ("frame", "count"),
    ("sim_time", "s"),
    ("x", "m"),
    ("y", "m"),
    ("z", "m"),
    ("heading", "rad"),
    ("speed", "m/s"),
    ("ax", "m/s^2"),
    ("ay", "m/s^2"),
    ("yaw_rate", "rad/s"),
    ("steer_angle", "rad"),
    ("throttle", "1"),
    ("brake", "1"),
    ("lap", "count"),
    ("seat_pitch", "rad"),
    ("seat_roll", "rad"),
    ("seat_yaw", "rad"),
)


def state_sample(vs: VehicleState, seat: PlatformState | None) -> list[float]:
    """One sample of the state stream (the seat's delivered pose; NaN before the platform is heard)."""
    nan = float("nan")
    pose = seat.delivered if seat is not None else None
    return [
        float(vs.frame), vs.sim_time, vs.x, vs.y, vs.z, vs.heading, vs.speed, vs.ax, vs.ay, vs.yaw_rate,
        vs.steer_angle, vs.throttle, vs.brake, float(vs.lap),
        pose.pitch if pose else nan, pose.roll if pose else nan, pose.yaw if pose else nan,
    ]  # fmt: skip

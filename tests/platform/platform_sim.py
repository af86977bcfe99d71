"""Test helpers: an ideal SMC3 plant for the core, and an independent check of emitted frames.

The checker recomputes every limit from the decoded target counts only (no access to the envelope's
internals), allowing exactly the error that rounding to integer counts can introduce.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass, field

from drivesim.services.platform import smc3
from drivesim.services.platform.core import Mode, SafetyConfig, SafetyController, SafetyOutput
from drivesim.services.platform.envelope import EnvelopeLimits, PoseCommand
from drivesim.services.platform.kinematics import NEUTRAL, KinematicsConfig, counts_to_pose, pose_to_counts

MS = 1_000_000


@dataclass
class IdealPlant:
    """Motors follow targets at `speed` counts/s; answers polls and the version query at once."""

    safety: SafetyController
    speed: float = 1200.0
    positions: dict[str, float] = field(default_factory=lambda: {"A": 512.0, "B": 512.0, "C": 512.0})
    targets: dict[str, int] = field(default_factory=lambda: {"A": 512, "B": 512, "C": 512})
    stuck: set[str] = field(default_factory=set)
    connected: bool = True
    # A controller that gets each frame `report_lag` frames late (a late serial path): it holds,
    # reports and drives to the target of that many frames ago. Plus an offset per channel on
    # what it reports holding (a corrupt read-back: one that says it holds something never sent).
    report_lag: int = 0
    target_offset: dict[str, int] = field(default_factory=dict)
    frames: list[tuple[int, tuple[int, int, int]]] = field(default_factory=list)
    last_ns: int = 0
    # The serial path stalled until this time, both ways, as a pty behind a starved kworker does
    # to the emulator: what the host writes meanwhile waits, the firmware's loop (and so its servo)
    # stands still; then it reads everything at once, answering each poll with the position it
    # last had, and only then catches up on the time that passed (towards the newest target).
    stall_until_ns: int | None = None
    # A servo lag (s): the motor closes on its target as a first-order lag, within `speed`
    # (0: it goes at full speed until it is there). The emulator's model has 0.05 s.
    lag_s: float = 0.0
    _held_back: list[bytes] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.targets = {c: round(p) for c, p in self.positions.items()}
        self.target_history: list[dict[str, int]] = [dict(self.targets)]

    def held_target(self, channel: str) -> int:
        return self.target_history[max(0, len(self.target_history) - 1 - self.report_lag)][channel]

    def reported_target(self, channel: str) -> int:
        return self.held_target(channel) + self.target_offset.get(channel, 0)

    def apply(self, now_ns: int, out: SafetyOutput) -> None:
        if self.stall_until_ns is not None:
            if now_ns < self.stall_until_ns:
                if self.connected and out.serial:
                    self._held_back.append(out.serial)
                return  # the firmware's loop stands still: no motion, no answer
            self.stall_until_ns = None
            waited, self._held_back = self._held_back, []
            for data in waited:
                self._serve(now_ns, data)
        dt = (now_ns - self.last_ns) / 1e9
        self.last_ns = now_ns
        for c in "ABC":
            if c not in self.stuck:
                step = self.speed * dt
                error = self.held_target(c) - self.positions[c]
                if self.lag_s > 0:
                    error *= -math.expm1(-dt / self.lag_s)
                self.positions[c] += max(-step, min(step, error))
        if not self.connected or not out.serial:
            return
        self._serve(now_ns, out.serial)

    def _serve(self, now_ns: int, serial: bytes) -> None:
        """Take what the host wrote: targets, and an answer to each poll (at once)."""
        decoded = smc3.decode_targets(serial)
        if decoded:
            for ch, v in decoded:
                self.targets[ch] = v
            self.target_history.append(dict(self.targets))
            by_channel = dict(decoded)
            kin = self.safety.kinematics
            first, second, third = (by_channel[m.channel] for m in kin.motors)
            self.frames.append((now_ns, (first, second, third)))
        replies = b""
        if smc3.FEEDBACK_POLL in serial:
            replies += b"".join(
                smc3.encode_position_reply(i + 1, round(self.positions[c]), self.reported_target(c))
                for i, c in enumerate("ABC")
            )
        if smc3.STATUS_POLL in serial:
            replies += b"".join(smc3.encode_status_reply(i + 1, 1, 0, 0) for i in range(3))
        if smc3.VERSION_QUERY in serial:
            replies += smc3.encode_frame("v", 0, smc3.EXPECTED_VERSION)
        if replies:
            self.safety.feed_serial(now_ns, replies)


def contiguous_runs(frames: list[tuple[int, tuple[int, int, int]]], period_ns: int) -> list[list[tuple[int, int, int]]]:
    runs: list[list[tuple[int, int, int]]] = []
    last_t = None
    for t, counts in frames:
        if last_t is None or t - last_t != period_ns:
            runs.append([])
        runs[-1].append(counts)
        last_t = t
    return runs


def check_frames(
    frames: list[tuple[int, tuple[int, int, int]]],
    limits: EnvelopeLimits,
    kin: KinematicsConfig,
    *,
    rate_deg_s: float | None = None,
    accel_deg_s2: float | None = None,
) -> None:
    """Assert every emitted frame is inside the envelope and within rate/accel/jerk limits."""
    dt = limits.frame_period_s
    g = kin.geometry
    cpd = min(m.counts_per_deg for m in kin.motors)
    # Worst-case pose error (deg) from rounding each count by ≤ 0.5.
    q_pitch = 0.5 / (cpd * g.pitch_gain)
    q_roll = 0.5 / (cpd * g.roll_gain)
    q_yaw = 0.5 / (cpd * g.yaw_gain)
    quant = (q_pitch, q_roll, q_yaw)
    rate = rate_deg_s if rate_deg_s is not None else limits.rate_max_deg_s
    accel = accel_deg_s2 if accel_deg_s2 is not None else limits.accel_max_deg_s2
    jerk = limits.jerk_max_deg_s3
    motor_max = limits.motor_angle_max_deg
    front_max = min(limits.front_travel_deg, motor_max)
    for run in contiguous_runs(frames, round(dt * 1e9)):
        poses = [[math.degrees(v) for v in counts_to_pose(c, kin)] for c in run]
        for counts, pose in zip(run, poses, strict=True):
            for m, c in zip(kin.motors, counts, strict=True):
                angle = abs(c - m.centre_count) / m.counts_per_deg
                assert angle <= motor_max + 0.5 / m.counts_per_deg, (counts, "motor angle")
            pitch, roll, yaw = pose
            # + 1e-9: float noise of the decoding itself (a pose exactly on a limit whose counts
            # both round outwards decodes to limit + q ± 1 ulp), as for the differences below.
            assert limits.pitch_min_deg - q_pitch - 1e-9 <= pitch <= limits.pitch_max_deg + q_pitch + 1e-9, pose
            assert abs(roll) <= limits.roll_max_deg + q_roll + 1e-9, pose
            assert abs(yaw) <= limits.yaw_max_deg + q_yaw + 1e-9, pose
            front = g.pitch_gain * abs(pitch) + g.roll_gain * abs(roll)
            assert front <= front_max + 1.0 / cpd + 1e-9, (pose, "front travel")
        for k in range(1, len(run)):
            for i in range(3):
                dc = abs(run[k][i] - run[k - 1][i])
                speed_counts = limits.motor_speed_max_deg_s * kin.motors[i].counts_per_deg * dt
                assert dc <= speed_counts + 1, (run[k - 1], run[k], "motor speed")
        for axis in range(3):
            p = [pose[axis] for pose in poses]
            q = quant[axis]
            for n in (1, 2, 5, 10, 20):
                h = n * dt
                for k in range(n, len(p)):
                    assert abs(p[k] - p[k - n]) <= rate * h + 2 * q + 1e-9, ("rate", axis, n, k)
                for k in range(2 * n, len(p)):
                    d2 = p[k] - 2 * p[k - n] + p[k - 2 * n]
                    assert abs(d2) <= accel * h * h + 4 * q + 1e-9, ("accel", axis, n, k, d2)
                for k in range(3 * n, len(p)):
                    d3 = p[k] - 3 * p[k - n] + 3 * p[k - 2 * n] - p[k - 3 * n]
                    assert abs(d3) <= jerk * h**3 + 8 * q + 1e-9, ("jerk", axis, n, k, d3)


TICK = 5 * MS
CFG = SafetyConfig()


class Rig:
    """A core, an ideal plant and a clock stepped every 5 ms."""

    def __init__(self, initial_pose=NEUTRAL, config=CFG):
        self.safety = SafetyController(config, now_ns=0)
        counts = pose_to_counts(initial_pose, config.kinematics)
        pos = {m.channel: float(c) for m, c in zip(config.kinematics.motors, counts, strict=True)}
        self.plant = IdealPlant(self.safety, positions=pos)
        self.now = 0
        self.frame = 0
        self.transitions = []
        self.outputs = []

    def tick(self, pose=None, *, seq=None):
        self.now += TICK
        cmd = None
        if pose is not None:
            self.frame += 1
            cmd = PoseCommand(self.frame if seq is None else seq, self.now, self.now, *pose)
        out = self.safety.step(self.now, cmd)
        self.transitions += out.transitions
        self.outputs.append(out)
        self.plant.apply(self.now, out)
        return out

    def run(self, seconds, pose_fn=None):
        for _ in range(round(seconds / 0.005)):
            self.tick(pose_fn(self.now) if pose_fn else None)

    def engage(self, pose_fn=lambda t: (0.0, 0.0, 0.0)):
        self.run(0.1)
        assert self.safety.arm(self.now) is None
        deadline = self.now + 15_000 * MS
        while self.safety.mode is not Mode.ACTIVE and self.now < deadline:
            self.tick(pose_fn(self.now))
        assert self.safety.mode is Mode.ACTIVE


def sine(amp_deg=4.0, hz=0.1):
    a = math.radians(amp_deg)
    return lambda t: (a * math.sin(2 * math.pi * hz * t / 1e9), a * math.cos(2 * math.pi * hz * t / 1e9), 0.5 * a)


def _dd_weights(ts: list[float]) -> list[float]:
    """Weights w_i of the divided difference x[t_0..t_m] = Σ w_i·x_i (distinct nodes)."""
    return [1.0 / math.prod(ti - tj for j, tj in enumerate(ts) if j != i) for i, ti in enumerate(ts)]


def real_time_violations(
    frames: list[tuple[int, tuple[int, int, int]]],
    limits: EnvelopeLimits,
    kin: KinematicsConfig,
    *,
    rate_deg_s: float | None = None,
    accel_deg_s2: float | None = None,
    jerk_deg_s3: float | None = None,
    spans: tuple[int, ...] = (1, 2, 5, 10),
) -> list[tuple[str, int, int, float, float]]:
    """Every limit broken in REAL time by written frames ``(now_ns, counts)``, as
    ``(what, axis, frame index, measured, allowed)``; empty when all hold.

    The measure is the divided differences of the written samples at their real stamps: rate
    ``x[t₀,t₁]``, acceleration ``2·x[t₀,t₁,t₂]``, jerk ``6·x[t₀..t₃]``. A C² trajectory whose first
    three derivatives stay within the limits gives samples within them at any stamps (mean value
    theorem for divided differences). Over every ``n``-th frame (``spans``) too: a slow excess
    that hides inside one frame's rounding allowance shows over longer spans. The allowance is
    exactly what rounding each pose to integer counts can do to that divided difference:
    ``q·m!·Σ|w_i|`` for the actual nodes. Motor speed: count differences over elapsed time,
    plus one count of rounding. The box and motor angles as :func:`check_frames`.
    """
    g = kin.geometry
    cpd = min(m.counts_per_deg for m in kin.motors)
    quant = (0.5 / (cpd * g.pitch_gain), 0.5 / (cpd * g.roll_gain), 0.5 / (cpd * g.yaw_gain))
    caps = (
        rate_deg_s if rate_deg_s is not None else limits.rate_max_deg_s,
        accel_deg_s2 if accel_deg_s2 is not None else limits.accel_max_deg_s2,
        jerk_deg_s3 if jerk_deg_s3 is not None else limits.jerk_max_deg_s3,
    )
    names = ("rate", "accel", "jerk")
    out: list[tuple[str, int, int, float, float]] = []
    motor_max = limits.motor_angle_max_deg
    front_max = min(limits.front_travel_deg, motor_max)
    times = [t / 1e9 for t, _ in frames]
    poses = [[math.degrees(v) for v in counts_to_pose(c, kin)] for _, c in frames]
    for k, ((_, counts), pose) in enumerate(zip(frames, poses, strict=True)):
        for i, (m, c) in enumerate(zip(kin.motors, counts, strict=True)):
            angle = abs(c - m.centre_count) / m.counts_per_deg
            if angle > motor_max + 0.5 / m.counts_per_deg:
                out.append(("motor angle", i, k, angle, motor_max))
        pitch, roll, yaw = pose
        if not limits.pitch_min_deg - quant[0] - 1e-9 <= pitch <= limits.pitch_max_deg + quant[0] + 1e-9:
            out.append(("pitch box", 0, k, pitch, limits.pitch_max_deg))
        if abs(roll) > limits.roll_max_deg + quant[1] + 1e-9:
            out.append(("roll box", 1, k, roll, limits.roll_max_deg))
        if abs(yaw) > limits.yaw_max_deg + quant[2] + 1e-9:
            out.append(("yaw box", 2, k, yaw, limits.yaw_max_deg))
        front = g.pitch_gain * abs(pitch) + g.roll_gain * abs(roll)
        if front > front_max + 1.0 / cpd + 1e-9:
            out.append(("front travel", 0, k, front, front_max))
    for k in range(1, len(frames)):
        h = times[k] - times[k - 1]
        for i, m in enumerate(kin.motors):
            speed = abs(frames[k][1][i] - frames[k - 1][1][i]) / h
            allowed = limits.motor_speed_max_deg_s * m.counts_per_deg + 1.0 / h
            if speed > allowed:
                out.append(("motor speed", i, k, speed / m.counts_per_deg, limits.motor_speed_max_deg_s))
    for n in spans:
        for order in (1, 2, 3):
            fact = math.factorial(order)
            for k in range(order * n, len(frames)):
                idx = [k - (order - i) * n for i in range(order + 1)]
                w = _dd_weights([times[i] for i in idx])
                slack = fact * sum(abs(v) for v in w)
                for axis in range(3):
                    value = fact * sum(wi * poses[i][axis] for wi, i in zip(w, idx, strict=True))
                    allowed = caps[order - 1] + quant[axis] * slack + 1e-9 * slack
                    if abs(value) > allowed:
                        out.append((names[order - 1], axis, k, value, caps[order - 1]))
    return out


# -- a core stepped as the shell steps it ------------------------------------------------------

DRIVE_CFG = SafetyConfig(limits=EnvelopeLimits(frame_period_s=0.5 / 90))  # as the service sets it at 90 Hz
DRIVE_TICK_NS = 5 * MS
PoseFn = Callable[[int], tuple[float, float, float]]


class Drive:
    """A core and an ideal plant stepped as the shell steps them: at each arrival, at its own
    ticks (with jitter), and at the core's ``next_write_ns`` wake-ups. Records each write's mode."""

    def __init__(self, config: SafetyConfig = DRIVE_CFG) -> None:
        self.safety = SafetyController(config, now_ns=0)
        self.plant = IdealPlant(self.safety)
        self.frame = 0
        self.now = 0
        self.write_modes: list[tuple[Mode, Mode]] = []  # (mode before, mode after) per write
        self.steps: list[tuple[int, bool, Mode, bool]] = []

    def run(self, arrivals_ns: list[int], pose_fn: PoseFn, end_ns: int, ticks_ns: list[int] | None = None) -> None:
        ticks = ticks_ns if ticks_ns is not None else list(range(self.now + DRIVE_TICK_NS, end_ns, DRIVE_TICK_NS))
        events = [(t, 1) for t in arrivals_ns] + [(t, 0) for t in ticks]
        wake = self.safety.next_write_ns()  # a slot pending from the previous run: the shell wakes for it
        if wake is not None:
            events.append((max(wake, self.now), 2))
        heapq.heapify(events)
        waking_at = wake  # the one wake-up for a slot the shell keeps (it sleeps until one deadline)
        while events:
            now, kind = heapq.heappop(events)
            if now < self.now or now >= end_ns:
                continue
            cmd = None
            if kind == 1:
                self.frame += 1
                cmd = PoseCommand(self.frame, now, now, *pose_fn(now))
            self.step(now, cmd)
            wake = self.safety.next_write_ns()
            if wake is not None and wake > now and wake != waking_at:
                heapq.heappush(events, (wake, 2))
                waking_at = wake
        self.now = end_ns

    def step(self, now: int, cmd: PoseCommand | None) -> None:
        self.now = now
        before = self.safety.mode
        out = self.safety.step(now, cmd)
        self.plant.apply(now, out)
        self.safety.look_at_phase()  # as the service's shell does, after the bytes
        wrote = bool(out.serial and smc3.decode_targets(out.serial))
        if wrote:
            self.write_modes.append((before, self.safety.mode))
        self.steps.append((now, cmd is not None, self.safety.mode, wrote))

    def arm(self, pose_fn: PoseFn, arrival_offset_ns: Callable[[], int] = lambda: 0) -> None:
        """A steady 90 Hz second, arm, and follow until ACTIVE (each arrival that much after its
        place on the 90 Hz grid)."""
        start = self.now
        self.run([start + round(k * 1e9 / 90) + arrival_offset_ns() for k in range(1, 10)], pose_fn, start + 100 * MS)
        assert self.safety.arm(self.now) is None
        t = self.now
        deadline = t + 20_000 * MS
        while self.safety.mode is not Mode.ACTIVE and t < deadline:
            self.run([t + round(k * 1e9 / 90) + arrival_offset_ns() for k in range(1, 91)], pose_fn, t + 1000 * MS)
            t = self.now
        assert self.safety.mode is Mode.ACTIVE

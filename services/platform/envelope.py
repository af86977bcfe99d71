"""The safety envelope: the small, pure gate between every pose command and the motors.

A person sits on this platform. This module is an *additional* software layer, not the safety
function:

* **A real rig needs a hardwired emergency stop that cuts motor power without any software**
  (IEC 60204-1 / ISO 13850). Nothing here, and nothing in the SMC3 protocol, can stop the motors
  if the PC, the USB link or the firmware misbehaves.
* **Stock SMC3 firmware holds its last target** — at full power for 15 s after the last frame, then
  at quartered PID output — **and never parks by itself.** It also drives every motor to mid-travel
  at power-up and on the DTR reset a port open can cause. Parking and soft start live in the host.

What the envelope enforces, whatever arrives:

* The **gate** (:class:`CommandGate`) rejects and counts non-finite values, absurd magnitudes,
  stale or future-stamped commands, duplicate and out-of-order sequence numbers.
* The **limiter** (:class:`MotionLimiter`) keeps every emitted pose inside a convex set ``C``:
  per-axis pose limits, the rear motor's angle limit, and the combined front-motor travel limit
  ``pitch_gain·|pitch| + roll_gain·|roll| ≤ front travel`` (pitch and roll share the front motors).
  It bounds per-axis rate, acceleration and jerk and every motor's speed, all computed against what
  it last emitted. It is stateful and never jumps: a rejected or missing command means the previous
  target is held and the output keeps moving smoothly towards it.

How the limiter guarantees the bounds (proof sketch, so the tests can check each step):

1. The target is mapped into ``C`` (box clamp, then scaling pitch/roll towards neutral if the front
   travel is exceeded — continuous, no jumps).
2. Stage 1 ``r`` moves along the straight line towards the target, the step scaled so that every
   axis moves ≤ ``rate·dt`` and every motor ≤ ``motor_speed·dt``. ``C`` is convex, so ``r ∈ C``.
3. Two moving averages (``N`` then ``M`` frames) follow. Each output is a convex combination of
   past ``r`` values, so it stays in ``C``; the averages are linear, so rate and motor-speed bounds
   carry through; ``|Δ²y| ≤ 2·rate·dt/N`` and ``|Δ³z| ≤ 2·max|Δ²y|/M`` give the acceleration and jerk
   bounds with ``N = ⌈2·rate/(accel·dt)⌉`` and ``M = ⌈4·rate/(N·jerk·dt²)⌉``.

The price is latency: about ``(N + M − 2)/2`` frames (≈ 0.19 s with the defaults). A time-optimal
jerk-limited filter would be faster; it must then pass the same property tests.

Limits are a frozen dataclass validated at construction; config that tries to widen them beyond
the H3 mechanics (or the engineering ceilings in ``reference/safety.md``) is rejected. There is no
API to change them at run time. Units: radians inside, degrees in the names that say ``_deg``.
"""

from __future__ import annotations

import hashlib
import math
from collections import deque
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from enum import Enum
from typing import Any

from drivesim.services.platform.kinematics import (
    NEUTRAL,
    Geometry,
    MotorAngles,
    Pose,
    pose_to_motor_angles,
)

NS_PER_S = 1_000_000_000


class EnvelopeConfigError(ValueError):
    """Invalid or widening envelope configuration. The service must refuse to arm."""


@dataclass(frozen=True, slots=True)
class MechanicalLimits:
    """The outer bounds no configuration may exceed."""

    pitch_min_deg: float
    pitch_max_deg: float
    roll_max_deg: float
    yaw_max_deg: float
    motor_angle_max_deg: float
    motor_speed_max_deg_s: float
    rate_max_deg_s: float
    accel_max_deg_s2: float
    jerk_max_deg_s3: float


# Pose range per the paper, motors 20° at 80°/s (unverified for the H3: measure on the rig);
# rate/accel/jerk ceilings are the engineering defaults of reference/safety.md §3.
H3_MECHANICAL = MechanicalLimits(
    pitch_min_deg=-4.4,
    pitch_max_deg=6.6,
    roll_max_deg=9.0,
    yaw_max_deg=10.0,
    motor_angle_max_deg=20.0,
    motor_speed_max_deg_s=80.0,
    rate_max_deg_s=30.0,
    accel_max_deg_s2=300.0,
    jerk_max_deg_s3=3000.0,
)


@dataclass(frozen=True, slots=True)
class EnvelopeLimits:
    """Configured envelope. Defaults are the H3 mechanics; every field may only be narrower."""

    pitch_min_deg: float = H3_MECHANICAL.pitch_min_deg
    pitch_max_deg: float = H3_MECHANICAL.pitch_max_deg
    roll_max_deg: float = H3_MECHANICAL.roll_max_deg
    yaw_max_deg: float = H3_MECHANICAL.yaw_max_deg
    # Combined front travel: pitch_gain·|pitch| + roll_gain·|roll| ≤ this (motor degrees).
    front_travel_deg: float = H3_MECHANICAL.motor_angle_max_deg
    motor_angle_max_deg: float = H3_MECHANICAL.motor_angle_max_deg
    motor_speed_max_deg_s: float = H3_MECHANICAL.motor_speed_max_deg_s
    rate_max_deg_s: float = H3_MECHANICAL.rate_max_deg_s
    accel_max_deg_s2: float = H3_MECHANICAL.accel_max_deg_s2
    jerk_max_deg_s3: float = H3_MECHANICAL.jerk_max_deg_s3
    frame_period_s: float = 0.01  # one serial update (three targets) per period
    command_max_age_s: float = 0.05
    command_max_future_s: float = 0.05
    absurd_deg: float = 90.0  # |angle| above this is a broken sender, not a big cue: reject

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise EnvelopeConfigError(f"{f.name} must be a finite number, got {value!r}")
        mech = H3_MECHANICAL
        if not mech.pitch_min_deg <= self.pitch_min_deg < 0.0:
            raise EnvelopeConfigError(f"pitch_min_deg must be in [{mech.pitch_min_deg}, 0), got {self.pitch_min_deg}")
        if not 0.0 < self.pitch_max_deg <= mech.pitch_max_deg:
            raise EnvelopeConfigError(f"pitch_max_deg must be in (0, {mech.pitch_max_deg}], got {self.pitch_max_deg}")
        ceilings = {
            "roll_max_deg": mech.roll_max_deg,
            "yaw_max_deg": mech.yaw_max_deg,
            "front_travel_deg": mech.motor_angle_max_deg,
            "motor_angle_max_deg": mech.motor_angle_max_deg,
            "motor_speed_max_deg_s": mech.motor_speed_max_deg_s,
            "rate_max_deg_s": mech.rate_max_deg_s,
            "accel_max_deg_s2": mech.accel_max_deg_s2,
            "jerk_max_deg_s3": mech.jerk_max_deg_s3,
        }
        for name, ceiling in ceilings.items():
            value = getattr(self, name)
            if not 0.0 < value <= ceiling:
                raise EnvelopeConfigError(f"{name} must be in (0, {ceiling}] (mechanics), got {value}")
        if not 0.001 <= self.frame_period_s <= 0.05:
            raise EnvelopeConfigError(f"frame_period_s must be in [0.001, 0.05], got {self.frame_period_s}")
        for name in ("command_max_age_s", "command_max_future_s"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise EnvelopeConfigError(f"{name} must be in (0, 1] s, got {getattr(self, name)}")
        if not 10.0 <= self.absurd_deg <= 180.0:
            raise EnvelopeConfigError(f"absurd_deg must be in [10, 180], got {self.absurd_deg}")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> EnvelopeLimits:
        """Load from config; unknown keys and any widening are rejected (EnvelopeConfigError)."""
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise EnvelopeConfigError(f"unknown envelope keys: {sorted(unknown)}")
        return cls(**dict(data))

    def fingerprint(self) -> str:
        """Stable hash of the limits, for the log (which limits was this session run with?)."""
        text = ",".join(f"{k}={v!r}" for k, v in sorted(asdict(self).items()))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


# ---------------------------------------------------------------------------------------------
# The gate


class RejectReason(Enum):
    MALFORMED = "malformed"  # wrong types, negative sequence number
    NON_FINITE = "non_finite"  # NaN or ±inf
    ABSURD = "absurd"  # finite but beyond any sensible pose (e.g. 1e308)
    STALE = "stale"  # source stamp older than command_max_age_s
    FUTURE = "future"  # source stamp further ahead than command_max_future_s
    DUPLICATE = "duplicate"  # same sequence number as the last accepted
    OUT_OF_ORDER = "out_of_order"  # sequence number below the last accepted


@dataclass(frozen=True, slots=True)
class PoseCommand:
    """A pose setpoint. ``seq`` is the frame id (strictly increasing per stream); stamp in ns."""

    seq: int
    stamp_ns: int
    pitch: float
    roll: float
    yaw: float

    @property
    def pose(self) -> Pose:
        return Pose(self.pitch, self.roll, self.yaw)


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


class CommandGate:
    """Validates commands; remembers the last accepted sequence number; counts every rejection."""

    __slots__ = ("_absurd", "_max_age_ns", "_max_future_ns", "accepted", "last_seq", "rejected")

    def __init__(self, limits: EnvelopeLimits) -> None:
        self._max_age_ns = int(limits.command_max_age_s * NS_PER_S)
        self._max_future_ns = int(limits.command_max_future_s * NS_PER_S)
        self._absurd = math.radians(limits.absurd_deg)
        self.last_seq: int | None = None
        self.accepted = 0
        self.rejected: dict[RejectReason, int] = dict.fromkeys(RejectReason, 0)

    def reset_sequence(self) -> None:
        """Accept a new stream (e.g. a restarted cueing service) — only on an explicit arm."""
        self.last_seq = None

    def check(self, now_ns: int, command: PoseCommand) -> RejectReason | None:
        reason = self._reason(now_ns, command)
        if reason is None:
            self.last_seq = command.seq
            self.accepted += 1
        else:
            self.rejected[reason] += 1
        return reason

    def _reason(self, now_ns: int, command: object) -> RejectReason | None:
        if not isinstance(command, PoseCommand):
            return RejectReason.MALFORMED
        seq, stamp = command.seq, command.stamp_ns
        values = (command.pitch, command.roll, command.yaw)
        if not _is_int(seq) or not _is_int(stamp) or seq < 0 or not all(_is_number(v) for v in values):
            return RejectReason.MALFORMED
        absurd = self._absurd
        for v in values:
            if not math.isfinite(v):
                return RejectReason.NON_FINITE
            if abs(v) > absurd:
                return RejectReason.ABSURD
        age = now_ns - stamp
        if age > self._max_age_ns:
            return RejectReason.STALE
        if -age > self._max_future_ns:
            return RejectReason.FUTURE
        last = self.last_seq
        if last is not None:
            if seq == last:
                return RejectReason.DUPLICATE
            if seq < last:
                return RejectReason.OUT_OF_ORDER
        return None


# ---------------------------------------------------------------------------------------------
# The convex set C


class EnvelopeRegion:
    """The convex set of allowed poses (radians) for given limits and geometry."""

    __slots__ = ("front_travel", "geometry", "pitch_max", "pitch_min", "roll_max", "yaw_max")

    def __init__(self, limits: EnvelopeLimits, geometry: Geometry) -> None:
        self.geometry = geometry
        front = math.radians(min(limits.front_travel_deg, limits.motor_angle_max_deg))
        motor = math.radians(limits.motor_angle_max_deg)
        self.front_travel = front
        self.pitch_min = max(math.radians(limits.pitch_min_deg), -front / geometry.pitch_gain)
        self.pitch_max = min(math.radians(limits.pitch_max_deg), front / geometry.pitch_gain)
        self.roll_max = min(math.radians(limits.roll_max_deg), front / geometry.roll_gain)
        self.yaw_max = min(math.radians(limits.yaw_max_deg), motor / geometry.yaw_gain)

    def clamp(self, pose: Pose) -> Pose:
        """Map any finite pose into C; continuous, identity inside C."""
        pitch = min(self.pitch_max, max(self.pitch_min, pose.pitch))
        roll = min(self.roll_max, max(-self.roll_max, pose.roll))
        yaw = min(self.yaw_max, max(-self.yaw_max, pose.yaw))
        g = self.geometry
        front = g.pitch_gain * abs(pitch) + g.roll_gain * abs(roll)
        if front > self.front_travel:
            # Scale pitch and roll together towards neutral; the box contains neutral, so the
            # result stays in the box. The tiny shrink keeps rounding on the inside.
            scale = self.front_travel / front * (1.0 - 1e-12)
            pitch *= scale
            roll *= scale
        return Pose(pitch, roll, yaw)

    def contains(self, pose: Pose, tolerance: float = 0.0) -> bool:
        g = self.geometry
        return (
            self.pitch_min - tolerance <= pose.pitch <= self.pitch_max + tolerance
            and abs(pose.roll) <= self.roll_max + tolerance
            and abs(pose.yaw) <= self.yaw_max + tolerance
            and g.pitch_gain * abs(pose.pitch) + g.roll_gain * abs(pose.roll)
            <= self.front_travel + tolerance * (g.pitch_gain + g.roll_gain)
        )

    def distance_outside(self, pose: Pose) -> float:
        """How far (radians, per axis, worst case) a pose lies outside C; 0 inside."""
        return max(
            abs(pose.pitch - self.clamp(pose).pitch),
            abs(pose.roll - self.clamp(pose).roll),
            abs(pose.yaw - self.clamp(pose).yaw),
        )


# ---------------------------------------------------------------------------------------------
# The limiter


class MotionLimiter:
    """Stateful limiter: one :meth:`step` per frame period. See the module docstring."""

    __slots__ = (
        "_motor_step",
        "_r",
        "_r_hist",
        "_rate_step",
        "_still",
        "_y_hist",
        "dt",
        "geometry",
        "m_frames",
        "n_frames",
        "output",
        "region",
    )

    def __init__(self, limits: EnvelopeLimits, geometry: Geometry, start: Pose = NEUTRAL):
        self.region = EnvelopeRegion(limits, geometry)
        self.geometry = geometry
        self.dt = limits.frame_period_s
        rate = math.radians(limits.rate_max_deg_s)
        accel = math.radians(limits.accel_max_deg_s2)
        jerk = math.radians(limits.jerk_max_deg_s3)
        self._rate_step = rate * self.dt
        self._motor_step = math.radians(limits.motor_speed_max_deg_s) * self.dt
        self.n_frames = max(1, math.ceil(2.0 * rate / (accel * self.dt)))
        self.m_frames = max(1, math.ceil(4.0 * rate / (self.n_frames * jerk * self.dt * self.dt)))
        self._r: list[float] = [0.0, 0.0, 0.0]
        self._r_hist: list[deque[float]] = []
        self._y_hist: list[deque[float]] = []
        self._still = 0
        self.output = Pose(0.0, 0.0, 0.0)
        self.reset(start)

    @property
    def latency_frames(self) -> float:
        return (self.n_frames + self.m_frames - 2) / 2.0

    def reset(self, pose: Pose) -> None:
        """Start at rest at ``pose`` (clamped into C). Only when no motion is commanded (boot, re-arm)."""
        start = self.region.clamp(pose) if all(math.isfinite(v) for v in pose) else Pose(0.0, 0.0, 0.0)
        self._r = list(start)
        self._r_hist = [deque([v] * self.n_frames, maxlen=self.n_frames) for v in start]
        self._y_hist = [deque([v] * self.m_frames, maxlen=self.m_frames) for v in start]
        self._still = self.n_frames + self.m_frames
        self.output = start

    @property
    def stage1(self) -> Pose:
        """Where the limiter is heading now (its rate-limited target)."""
        return Pose(self._r[0], self._r[1], self._r[2])

    @property
    def stationary(self) -> bool:
        """True when the output has settled (no motion in the pipeline)."""
        return self._still >= self.n_frames + self.m_frames

    def step(self, target: Pose) -> Pose:
        """Advance one frame towards ``target``; returns the limited pose to emit."""
        if not (math.isfinite(target[0]) and math.isfinite(target[1]) and math.isfinite(target[2])):
            target = self.stage1  # defensive: the gate already refuses these
        x = self.region.clamp(target)
        r = self._r
        d0, d1, d2 = x[0] - r[0], x[1] - r[1], x[2] - r[2]
        scale = 1.0
        rate_step = self._rate_step
        for d in (d0, d1, d2):
            if abs(d) * scale > rate_step:
                scale = rate_step / abs(d)
        g = self.geometry
        pitch_part, roll_part = g.pitch_gain * d0, g.roll_gain * d1
        motor_step = self._motor_step
        for du in (pitch_part + roll_part, pitch_part - roll_part, g.yaw_gain * d2):
            if abs(du) * scale > motor_step:
                scale = motor_step / abs(du)
        # Within reach: land exactly on the (in-C) target rather than an ulp beside it.
        new_r = [x[0], x[1], x[2]] if scale >= 1.0 else [r[0] + scale * d0, r[1] + scale * d1, r[2] + scale * d2]
        if new_r == r:
            self._still += 1
        else:
            self._still = 0
        self._r = new_r
        out = [0.0, 0.0, 0.0]
        n, m = self.n_frames, self.m_frames
        for axis in range(3):
            r_hist = self._r_hist[axis]
            r_hist.append(new_r[axis])
            y_hist = self._y_hist[axis]
            y_hist.append(math.fsum(r_hist) / n)
            out[axis] = math.fsum(y_hist) / m
        # Rounding can leave a convex combination an ulp outside C; pull it back (sub-nanoradian).
        region = self.region
        pose = Pose(
            min(region.pitch_max, max(region.pitch_min, out[0])),
            min(region.roll_max, max(-region.roll_max, out[1])),
            min(region.yaw_max, max(-region.yaw_max, out[2])),
        )
        self.output = pose
        return pose

    def motor_angles(self) -> MotorAngles:
        return pose_to_motor_angles(self.output, self.geometry)


# ---------------------------------------------------------------------------------------------
# Slow reference for soft start and park


class Ramp:
    """Vector rate- and acceleration-limited reference (soft start, park), radians.

    The velocity is always a vector along the remaining path and its norm is limited, so every
    axis's rate and acceleration are below the limits; from rest towards a fixed target the path is
    a straight line (stays inside the convex envelope).
    """

    __slots__ = ("pos", "vel")

    def __init__(self, start: Pose = NEUTRAL) -> None:
        self.pos: list[float] = list(start)
        self.vel: list[float] = [0.0, 0.0, 0.0]

    def reset(self, start: Pose) -> None:
        self.pos = list(start)
        self.vel = [0.0, 0.0, 0.0]

    @property
    def pose(self) -> Pose:
        return Pose(self.pos[0], self.pos[1], self.pos[2])

    def distance(self, target: Pose) -> float:
        p = self.pos
        return math.sqrt((target[0] - p[0]) ** 2 + (target[1] - p[1]) ** 2 + (target[2] - p[2]) ** 2)

    @property
    def speed(self) -> float:
        v = self.vel
        return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])

    def step(
        self,
        target: Pose,
        rate_max: float,
        accel_max: float,
        dt: float,
        target_velocity: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> Pose:
        """One step towards ``target``; ``target_velocity`` (feed-forward) lets it catch a moving one."""
        p, v = self.pos, self.vel
        d = [target[0] - p[0], target[1] - p[1], target[2] - p[2]]
        dist = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        a_dt = accel_max * dt
        if dist <= 1e-12 and self.speed <= a_dt:
            # Arrived: settle exactly, so the limiter downstream sees a constant and comes to rest.
            self.pos = [target[0], target[1], target[2]]
            self.vel = [0.0, 0.0, 0.0]
            return self.pose
        if dist > 0.0:
            # Largest speed from which discrete braking at accel_max still stops at the target.
            brake = a_dt * (math.sqrt(2.0 * dist / (a_dt * dt) + 0.25) - 0.5)
            speed = min(rate_max, brake, dist / dt)
            want = [d[0] / dist * speed, d[1] / dist * speed, d[2] / dist * speed]
        else:
            want = [0.0, 0.0, 0.0]
        tv = target_velocity
        if tv[0] or tv[1] or tv[2]:
            want = [want[0] + tv[0], want[1] + tv[1], want[2] + tv[2]]
            norm = math.sqrt(want[0] * want[0] + want[1] * want[1] + want[2] * want[2])
            if norm > rate_max:
                want = [w * rate_max / norm for w in want]
        dv = [want[0] - v[0], want[1] - v[1], want[2] - v[2]]
        dv_norm = math.sqrt(dv[0] * dv[0] + dv[1] * dv[1] + dv[2] * dv[2])
        if dv_norm > a_dt:
            k = a_dt / dv_norm
            dv = [dv[0] * k, dv[1] * k, dv[2] * k]
        nv = [v[0] + dv[0], v[1] + dv[1], v[2] + dv[2]]
        speed_now = math.sqrt(nv[0] * nv[0] + nv[1] * nv[1] + nv[2] * nv[2])
        if speed_now > rate_max:
            k = rate_max / speed_now
            nv = [nv[0] * k, nv[1] * k, nv[2] * k]
        self.vel = nv
        self.pos = [p[0] + nv[0] * dt, p[1] + nv[1] * dt, p[2] + nv[2] * dt]
        return self.pose


# ---------------------------------------------------------------------------------------------
# Gate + limiter in one, for standalone use and tests


@dataclass(frozen=True, slots=True)
class EnvelopeOutput:
    pose: Pose  # limited pose to emit (radians)
    motor_angles: MotorAngles  # radians
    target: Pose  # the target the limiter is following (last accepted command, clamped)
    rejected: RejectReason | None  # why this tick's command was refused, if it was


class Envelope:
    """Gate + limiter: one :meth:`step` per frame; rejected or missing commands hold the target."""

    __slots__ = ("gate", "limiter", "limits", "target")

    def __init__(self, limits: EnvelopeLimits, geometry: Geometry, start: Pose = NEUTRAL):
        self.limits = limits
        self.gate = CommandGate(limits)
        self.limiter = MotionLimiter(limits, geometry, start)
        self.target = self.limiter.output

    def reset(self, pose: Pose) -> None:
        self.limiter.reset(pose)
        self.target = self.limiter.output

    def step(self, now_ns: int, command: PoseCommand | None) -> EnvelopeOutput:
        reason = None
        if command is not None:
            reason = self.gate.check(now_ns, command)
            if reason is None:
                self.target = self.limiter.region.clamp(command.pose)
        pose = self.limiter.step(self.target)
        return EnvelopeOutput(pose, self.limiter.motor_angles(), self.target, reason)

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

How the limiter works: a discrete-time jerk-limited tracker per axis with a braking check, and no
fixed delay. Units inside are radians and *per frame*: for an axis, ``x`` is the emitted position,
``d1 = Δx``, ``d2 = Δ²x``, ``d3 = Δ³x`` — exactly the finite differences the tests take of the
emitted frames — with caps ``J = jerk·dt³``, ``A = accel·dt²`` and ``V_i = min(rate, motor_speed /
gain_i)·dt``; ``M = motor_speed·dt``, ``F`` the front travel.

1. The target is mapped into ``C`` (box clamp, then scaling pitch/roll towards neutral if the front
   travel is exceeded — continuous, no jumps). Non-finite targets hold the last one.
2. Each axis proposes a candidate new frame (never checked for safety at this point):
   *exact tracking* — land on the target this very frame — when the needed ``|d3| ≤ J`` and the
   resulting state matches the target's own motion (its differences) to within one jerk step;
   otherwise *closing in* time-optimally: the ``d2`` whose braking manoeuvre (below), relative to
   the target moving on at its own speed, comes to rest on the target (a bracket and a few
   regula-falsi steps; the bracket ends are the fastest changes that do not overshoot ``V_i``).
   The output approaches a step target without overshoot and follows a moving one a braking
   distance behind (below): never exactly on it, as that would carry it past the target if the
   target stopped dead.
3. **Braking law B** (``_brake``): a fixed, stateless rule mapping ``(d1, d2)`` to the next ``d2``
   with ``|Δd2| ≤ J`` and ``|d2| ≤ A``, which brings ``d1`` to zero as fast as it can and reaches
   *exact* rest (``d1 = d2 = 0``) through a terminal rule. The *braking path* of a state is the
   sequence of frames obtained by iterating B (the same float operations as a real frame) until
   exact rest.
4. **Safety check.** A state ``s`` is *safe* when its braking path reaches rest within ``K`` frames
   and every frame on it is inside the axis's box bounds with ``|d1| ≤ V_i`` and ``|d2| ≤ A``
   (``_path`` simulates it and returns ``R = max|x|``, ``W = max|d1|`` and the rest point), and the
   pitch and roll paths together satisfy ``pg·R_p + rg·R_r ≤ F`` and ``pg·W_p + rg·W_r ≤ M``.
   **The corridor:** every frame of the path must also lie in the hull of the current braking
   path and the new target (``_blo``, ``_bhi``), so the output never goes beyond anything it was
   asked for: a command that dips and recovers faster than the seat can follow is cut short, not
   overshot (issue 21: the 1→2 upshift's dip 6.6 → 2.5 → 6.4°). A candidate that would follow
   the target's motion but fails the check is replaced by the one that closes in on where the
   target is now.
   A candidate is accepted only if it is safe; otherwise the limiter bisects the jerk between B's
   step (λ = 0) and the candidate (λ = 1) — per axis for the box/rate checks, then jointly (one λ
   for pitch and roll) for the shared front motors — and keeps the largest safe λ found.
5. **Why the bounds hold.** *Invariant:* the current state is safe (for the coupled terms, with
   stored upper bounds ``R``, ``W``). At :meth:`MotionLimiter.reset` it holds: rest inside ``C``,
   the path is the single frame, ``R = |x|``, ``W = 0``. Each step either accepts a candidate that
   was checked safe, or takes B's step (λ = 0). B's step needs no check: B is a fixed feedback
   law, so the braking path of the B-successor is exactly the tail of the current braking path
   (same floats), hence inside the same bounds, at rest one frame sooner, and with ``R``, ``W``
   no larger — the stored bounds stay valid (and it lies in the corridor, which contains the
   current path by construction). So the invariant holds for ever, whatever the
   targets (jumps to the far edge, reversals at full speed). Every emitted frame is the first
   frame of a safe path, therefore: inside the box and, since ``|x| ≤ R``,
   ``pg·|pitch| + rg·|roll| ≤ pg·R_p + rg·R_r ≤ F`` (and ``F ≤ motor_angle_max``, rear motor via
   ``yaw_max``): inside ``C`` and within every motor angle. Per-axis rate ``|d1| ≤ V_i ≤ rate·dt``;
   front motor speed ``|pg·d1_p ± rg·d1_r| ≤ pg·W_p + rg·W_r ≤ M``, rear ``yg·|d1_y| ≤ M``;
   ``|d2| ≤ A``; and ``|d3| ≤ J`` because every candidate, B's step and their convex
   combinations change ``d2`` by at most ``J``. The coupling is handled conservatively: each axis's
   worst ``|x|`` and ``|d1|`` over its *whole* braking path are summed, as if they coincided.
   Bounds over ``n`` frames follow by summing (``|Δ_n x| ≤ n·V``, ``|Δ²_n x| ≤ n²·A``, ``|Δ³_n x| ≤
   n³·J``), which is how ``tests/platform/platform_sim.py`` measures them. All of this holds up to
   float rounding of the differences of the emitted values (~1e-16 rad); the safety check
   compares the very floats that will be emitted.
6. The tracking logic (step 2) affects only how well the target is followed, never safety; the
   check is in step 4. **Lag** is reported, not hidden: ``tracking_error`` (target − output now),
   ``peak_tracking_error`` and ``frames_off`` (frames more than ``LAG_REPORT_RAD`` off), in the
   platform's status as ``limiter_lag``. Cost: a handful of short path simulations per axis (≈ 20 µs per frame for
   three axes when tracking smooth motion, more while a limit binds; see the tests).

Limits are a frozen dataclass validated at construction; config that tries to widen them beyond
the H3 mechanics (or the engineering ceilings of the safety requirements reference) is rejected. There is no
API to change them at run time. Units: radians inside, degrees in the names that say ``_deg``.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from enum import Enum
from typing import Any

from drivesim.services.platform.kinematics import (
    NEUTRAL,
    Geometry,
    SeatPose,
)

NS_PER_S = 1_000_000_000
_KMAX_CAP = 400  # frames of braking the limiter simulates at most
_BISECT = 6  # bisection steps when a limit binds (resolution 1/64 of the wanted jerk change)
_Summary = tuple[float, float, float, float, float]  # braking path: (max |x|, max |d1|, rest x, min x, max x)
_Frame = tuple[float, float, float, _Summary]  # (d2, d1, x, path summary)
LAG_REPORT_RAD = math.radians(0.5)  # the lag report counts frames off the target by more than this
_SECANT = 3  # regula-falsi steps when closing in on a target
_SURE = 1.0 + 1e-9  # margin of the braking law's sure-term test, far above float rounding (_brake)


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


# SeatPose range per the paper, motors 20° at 80°/s (unverified for the H3: measure on the rig);
# rate/accel/jerk ceilings are the engineering defaults of the safety requirements reference (§3).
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
    MALFORMED = "malformed"  # wrong types, negative frame id
    NON_FINITE = "non_finite"  # NaN or ±inf
    ABSURD = "absurd"  # finite but beyond any sensible pose (e.g. 1e308)
    STALE = "stale"  # source stamp older than command_max_age_s
    FUTURE = "future"  # source stamp further ahead than command_max_future_s
    DUPLICATE = "duplicate"  # same frame id as the last accepted
    OUT_OF_ORDER = "out_of_order"  # frame id below the last accepted


@dataclass(frozen=True, slots=True)
class PoseCommand:
    """A pose setpoint for one physics frame.

    ``frame`` is the physics frame id (strictly increasing per stream). ``source_stamp_ns`` is the
    sender's stamp and ``received_ns`` the arrival in this process, both on the platform's
    monotonic clock (the service maps the sender's wall-clock stamp onto it): the gate judges age
    and future stamps by the first, the write grid's phase follows the second."""

    frame: int
    source_stamp_ns: int
    received_ns: int
    pitch: float
    roll: float
    yaw: float

    @property
    def pose(self) -> SeatPose:
        return SeatPose(self.pitch, self.roll, self.yaw)


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


class CommandGate:
    """Validates commands; remembers the last accepted frame id; counts every rejection."""

    __slots__ = ("_absurd", "_max_age_ns", "_max_future_ns", "accepted", "last_frame", "rejected")

    def __init__(self, limits: EnvelopeLimits) -> None:
        self._max_age_ns = int(limits.command_max_age_s * NS_PER_S)
        self._max_future_ns = int(limits.command_max_future_s * NS_PER_S)
        self._absurd = math.radians(limits.absurd_deg)
        self.last_frame: int | None = None
        self.accepted = 0
        self.rejected: dict[RejectReason, int] = dict.fromkeys(RejectReason, 0)

    def reset_frames(self) -> None:
        """Accept a new stream (e.g. a restarted cueing service) — only on an explicit arm."""
        self.last_frame = None

    def check(self, now_ns: int, command: PoseCommand) -> RejectReason | None:
        reason = self._reason(now_ns, command)
        if reason is None:
            self.last_frame = command.frame
            self.accepted += 1
        else:
            self.rejected[reason] += 1
        return reason

    def _reason(self, now_ns: int, command: object) -> RejectReason | None:
        if not isinstance(command, PoseCommand):
            return RejectReason.MALFORMED
        frame, stamp = command.frame, command.source_stamp_ns
        values = (command.pitch, command.roll, command.yaw)
        if (
            not _is_int(frame)
            or not _is_int(stamp)
            or not _is_int(command.received_ns)
            or frame < 0
            or not all(_is_number(v) for v in values)
        ):
            return RejectReason.MALFORMED
        absurd = self._absurd
        for v in values:
            # An int is finite, and one beyond any float (10**400) must not overflow isfinite.
            if isinstance(v, float) and not math.isfinite(v):
                return RejectReason.NON_FINITE
            if abs(v) > absurd:
                return RejectReason.ABSURD
        age = now_ns - stamp
        if age > self._max_age_ns:
            return RejectReason.STALE
        if -age > self._max_future_ns:
            return RejectReason.FUTURE
        last = self.last_frame
        if last is not None:
            if frame == last:
                return RejectReason.DUPLICATE
            if frame < last:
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

    def clamp(self, pose: SeatPose) -> SeatPose:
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
        return SeatPose(pitch, roll, yaw)

    def contains(self, pose: SeatPose, tolerance: float = 0.0) -> bool:
        g = self.geometry
        return (
            self.pitch_min - tolerance <= pose.pitch <= self.pitch_max + tolerance
            and abs(pose.roll) <= self.roll_max + tolerance
            and abs(pose.yaw) <= self.yaw_max + tolerance
            and g.pitch_gain * abs(pose.pitch) + g.roll_gain * abs(pose.roll)
            <= self.front_travel + tolerance * (g.pitch_gain + g.roll_gain)
        )

    def distance_outside(self, pose: SeatPose) -> float:
        """How far (radians, per axis, worst case) a pose lies outside C; 0 inside."""
        return max(
            abs(pose.pitch - self.clamp(pose).pitch),
            abs(pose.roll - self.clamp(pose).roll),
            abs(pose.yaw - self.clamp(pose).yaw),
        )


# ---------------------------------------------------------------------------------------------
# The limiter


class MotionLimiter:
    """Stateful limiter: one :meth:`step` per frame period. See the module docstring.

    State per axis (radians, per-frame units): the last emitted position ``x``, its first and
    second differences ``d1``, ``d2`` (so ``d1/dt`` is the rate, ``d2/dt²`` the acceleration), and
    a conservative summary of the braking path from the current state (largest ``|x|`` and
    ``|d1|`` on it, and where it comes to rest).
    """

    __slots__ = (
        "_a",
        "_bhi",
        "_blo",
        "_d1",
        "_d2",
        "_hi",
        "_j",
        "_j2",
        "_jh",
        "_kmax",
        "_lo",
        "_motor_step",
        "_peak",
        "_pmax",
        "_pmin",
        "_reach",
        "_small",
        "_stop",
        "_target",
        "_vcap",
        "_vt",
        "_x",
        "dt",
        "frames",
        "frames_off",
        "geometry",
        "output",
        "peak_tracking_error",
        "region",
        "tracking_error",
    )

    def __init__(self, limits: EnvelopeLimits, geometry: Geometry, start: SeatPose = NEUTRAL):
        self.region = region = EnvelopeRegion(limits, geometry)
        self.geometry = geometry
        self.dt = dt = limits.frame_period_s
        rate_step = math.radians(limits.rate_max_deg_s) * dt
        self._motor_step = motor_step = math.radians(limits.motor_speed_max_deg_s) * dt
        self._a = math.radians(limits.accel_max_deg_s2) * dt * dt
        self._j = math.radians(limits.jerk_max_deg_s3) * dt * dt * dt
        self._small = min(self._a, self._j)
        self._j2 = 2.0 * self._j  # for the braking law's sure-term test (_brake)
        self._jh = 0.5 * self._j
        gains = (geometry.pitch_gain, geometry.roll_gain, geometry.yaw_gain)
        self._vcap = tuple(min(rate_step, motor_step / g) for g in gains)
        self._lo = (region.pitch_min, -region.roll_max, -region.yaw_max)
        self._hi = (region.pitch_max, region.roll_max, region.yaw_max)
        # Longest braking manoeuvre we simulate (frames): full rate to rest takes about
        # rate/accel + accel/jerk; beyond the cap a state counts as unsafe (conservative).
        v = max(self._vcap)
        self._kmax = min(_KMAX_CAP, math.ceil(2.0 * (v / self._a + self._a / self._j)) + 10)
        self._x = [0.0, 0.0, 0.0]
        self._d1 = [0.0, 0.0, 0.0]
        self._d2 = [0.0, 0.0, 0.0]
        self._reach = [0.0, 0.0, 0.0]
        self._pmin = [0.0, 0.0, 0.0]
        self._pmax = [0.0, 0.0, 0.0]
        self._peak = [0.0, 0.0, 0.0]
        self._stop = [0.0, 0.0, 0.0]
        self._vt = [0.0, 0.0, 0.0]
        self._blo = list(self._lo)
        self._bhi = list(self._hi)
        self._target = NEUTRAL
        self.output = NEUTRAL
        # The lag report: how far the output is behind its (clamped) target now, the largest such
        # gap since the limiter was built, and how many frames were off by more than LAG_REPORT_RAD.
        self.tracking_error = SeatPose(0.0, 0.0, 0.0)
        self.peak_tracking_error = [0.0, 0.0, 0.0]
        self.frames = 0
        self.frames_off = 0
        self.reset(start)

    def lag_report(self) -> dict[str, Any]:
        """The limiter's lag for a status page: degrees, per axis (pitch, roll, yaw)."""
        return {
            "error_deg": [round(math.degrees(v), 3) for v in self.tracking_error],
            "peak_error_deg": [round(math.degrees(v), 3) for v in self.peak_tracking_error],
            "frames": self.frames,
            "frames_off": self.frames_off,
            "off_threshold_deg": math.degrees(LAG_REPORT_RAD),
        }

    def reset(self, pose: SeatPose) -> None:
        """Start at rest at ``pose`` (clamped into C). Only when no motion is commanded (boot, re-arm)."""
        start = self.region.clamp(pose) if all(math.isfinite(v) for v in pose) else SeatPose(0.0, 0.0, 0.0)
        self._x = list(start)
        self._d1 = [0.0, 0.0, 0.0]
        self._d2 = [0.0, 0.0, 0.0]
        self._reach = [abs(v) for v in start]
        self._pmin = list(start)
        self._pmax = list(start)
        self._peak = [0.0, 0.0, 0.0]
        self._stop = list(start)
        self._vt = [0.0, 0.0, 0.0]
        self._target = start
        self.output = start
        self.tracking_error = SeatPose(0.0, 0.0, 0.0)

    @property
    def rest_pose(self) -> SeatPose:
        """Where the output comes to rest if it brakes now (a hold here stops without overshoot)."""
        s = self._stop
        return SeatPose(s[0], s[1], s[2])

    @property
    def committed_range(self) -> tuple[SeatPose, SeatPose]:
        """Per axis, the lowest and highest position on the braking path from now: the output
        stays inside it if the target holds at :attr:`rest_pose`, and every later output stays
        inside the hull of it and the targets given from now on (the corridor)."""
        lo, hi = self._pmin, self._pmax
        return SeatPose(lo[0], lo[1], lo[2]), SeatPose(hi[0], hi[1], hi[2])

    @property
    def stationary(self) -> bool:
        """True when the output is at rest on its (clamped) target: nothing more will move."""
        d1, d2 = self._d1, self._d2
        return (
            d1[0] == 0.0
            and d1[1] == 0.0
            and d1[2] == 0.0
            and d2[0] == 0.0
            and d2[1] == 0.0
            and d2[2] == 0.0
            and self.output == self._target
        )

    # -- the braking manoeuvre ------------------------------------------------------------------

    def _brake(self, d1: float, d2: float) -> float:
        """The braking law B: the next second difference that brings ``d1`` to rest fastest.

        Terminal: when ``d1`` can be zeroed now and ``d2`` next frame within the jerk limit, do
        exactly that (so rest is reached exactly). Otherwise, moving in direction ``sign``, take
        the largest deceleration ``q`` from which releasing it at ``+j`` per frame still ends with
        ``sign·d1 ≥ 0`` (``f(q) = q(k+1) − j·k(k+1)/2 ≤ sign·d1`` with ``k = ⌈q/j⌉ − 1``, solved
        exactly), limited to one jerk step from ``d2`` and to the acceleration limit.

        :meth:`_path` and :meth:`_rest_offset` inline this law (speed) with the same floats; tests
        check they agree bit for bit. They take the jerk and acceleration terms
        ``v = max(u2 - j, -a)`` first and compute the release term ``q`` (a square root) only
        where it may be the largest: for *any* integer ``k ≥ 0``, ``q = u1/(k+1) + j·k/2 ≥
        √(2·u1·j) − j/2`` (AM–GM on ``m = k + 1``), so ``v > 0``, or ``2·u1·j > (j/2 − v)²·_SURE``,
        means ``q > −v`` by a margin (1e-9 relative) far above the few roundings on either side:
        ``−q < v`` as computed, and B's step is ``v`` whatever ``q`` is. Where ``q`` is computed,
        the largest of the three is taken as here; a tie of ``−q`` with ``v`` is the same float
        (both zero would need ``u1 = 0`` and ``u2 = j``: a terminal state).
        """
        j = self._j
        small = self._small
        if -small <= d1 <= small and -j <= d1 + d2 <= j:
            return -d1  # terminal: d1 becomes exactly 0 now, d2 exactly 0 next frame
        if d1 > 0.0 or (d1 == 0.0 and d2 > 0.0):
            u1, u2, sign = d1, d2, 1.0
        else:
            u1, u2, sign = -d1, -d2, -1.0
        k = math.floor((math.sqrt(1.0 + 8.0 * u1 / j) - 1.0) * 0.5)
        u = u1 / (k + 1) + j * k * 0.5
        # max(-u, u2 - j, -a), written out (the same first-of-the-largest; a call less)
        u = -u
        if u2 - j > u:
            u = u2 - j
        if -self._a > u:
            u = -self._a
        if u > u2 + j:
            u = u2 + j
        return sign * u

    def _path(self, axis: int, x: float, d1: float, d2: float) -> _Summary | None:
        """Simulate B from (x, d1, d2) to exact rest; ``(max |x|, max |d1|, rest x, min x, max x)``
        or None if unsafe.

        Unsafe: any position outside this frame's corridor (``_blo``, ``_bhi``: the axis's box
        bounds narrowed to the hull of the current braking path and the target), any ``|d1|``
        above its cap, ``|d2|`` above the acceleration limit, or no exact rest within ``_kmax``
        frames.

        The same floats as iterating :meth:`_brake` frame by frame, with the terminal rule's two
        frames taken at once: from a terminal state B gives ``d2 = -d1``, so ``d1`` becomes
        exactly ``+0.0`` and ``x`` moves by ``+0.0`` (no new extreme, nothing outside); the next
        frame is rest if ``d1`` was already zero, else B's terminal rule again (``d2 = -0.0``,
        the same ``x``) and rest the frame after. Rest within the horizon is then known without
        stepping those frames. A B step that is not terminal never lands on exact rest (with
        ``d1`` zero it is not terminal only if ``|d2| > j``, and the new ``d2`` is then
        ``±(|d2| − j) ≠ 0``), so rest is checked once, before the loop.
        """
        lo, hi, vcap, a = self._blo[axis], self._bhi[axis], self._vcap[axis], self._a
        if not (lo <= x <= hi and -vcap <= d1 <= vcap and -a <= d2 <= a):
            return None
        mn = mx = x
        peak = d1 if d1 >= 0.0 else -d1
        if d1 == 0.0 and d2 == 0.0:
            return (mx if mx >= -mn else -mn), peak, x, mn, mx
        j, small, sqrt, floor, kmax = self._j, self._small, math.sqrt, math.floor, self._kmax
        j2, jh = self._j2, self._jh
        for frame in range(kmax):
            if -small <= d1 <= small and -j <= d1 + d2 <= j:
                # Terminal: at rest after frame + 1 (d1 already zero) or frame + 2 steps of B,
                # which must lie within the horizon as when stepped one by one.
                if frame + (1 if d1 == 0.0 else 2) < kmax:
                    return (mx if mx >= -mn else -mn), peak, x + 0.0, mn, mx
                return None
            # d2 = self._brake(d1, d2), inlined (its non-terminal part):
            if d1 > 0.0 or (d1 == 0.0 and d2 > 0.0):
                u1, u2, sign = d1, d2, 1.0
            else:
                u1, u2, sign = -d1, -d2, -1.0
            # B's max(-q, u2 - j, -a) (q the release term), its jerk and acceleration terms
            # first: q, a square root, only where it may be the largest (_brake: why it is exact).
            u = u2 - j
            if -a > u:
                u = -a
            if u <= 0.0 and u1 * j2 <= (jh - u) * (jh - u) * _SURE:
                k = floor((sqrt(1.0 + 8.0 * u1 / j) - 1.0) * 0.5)
                w = -(u1 / (k + 1) + j * k * 0.5)
                if w > u:
                    u = w
            if u > u2 + j:
                u = u2 + j
            d2 = sign * u
            d1 = d1 + d2
            x = x + d1
            if not (lo <= x <= hi and -vcap <= d1 <= vcap):
                return None
            if x > mx:
                mx = x
            elif x < mn:
                mn = x
            if d1 > peak or -d1 > peak:
                peak = d1 if d1 >= 0.0 else -d1
        return None

    def _rest_offset(self, y: float, y1: float, y2: float) -> float:
        """Where braking with B from relative state (y, y1, y2) comes to rest (y at y1 = y2 = 0).

        Iterates B as :meth:`_path` does (the terminal rule's frames at once: each moves ``y`` by
        ``+0.0``); past the horizon, where the last frame left it."""
        if y1 == 0.0 and y2 == 0.0:
            return y
        j, small, a, sqrt, floor = self._j, self._small, self._a, math.sqrt, math.floor
        j2, jh = self._j2, self._jh
        for _ in range(self._kmax):
            if -small <= y1 <= small and -j <= y1 + y2 <= j:
                return y + 0.0  # terminal: y1 becomes exactly +0.0, rest within two frames
            # y2 = self._brake(y1, y2), inlined (its non-terminal part):
            if y1 > 0.0 or (y1 == 0.0 and y2 > 0.0):
                u1, u2, sign = y1, y2, 1.0
            else:
                u1, u2, sign = -y1, -y2, -1.0
            # B's max(-q, u2 - j, -a) (q the release term), its jerk and acceleration terms
            # first: q, a square root, only where it may be the largest (_brake: why it is exact).
            u = u2 - j
            if -a > u:
                u = -a
            if u <= 0.0 and u1 * j2 <= (jh - u) * (jh - u) * _SURE:
                k = floor((sqrt(1.0 + 8.0 * u1 / j) - 1.0) * 0.5)
                w = -(u1 / (k + 1) + j * k * 0.5)
                if w > u:
                    u = w
            if u > u2 + j:
                u = u2 + j
            y2 = sign * u
            y1 = y1 + y2
            y = y + y1
        return y

    # -- tracking -------------------------------------------------------------------------------

    def _propose(self, axis: int, t: float, vt: float, at: float) -> tuple[float, float, float]:
        """The tracking candidate ``(d2, d1, x)`` for the new frame; no safety check here."""
        x, d1, d2 = self._x[axis], self._d1[axis], self._d2[axis]
        j, small = self._j, self._small
        # Exact tracking: land on the target this frame, if the jerk allows it and the state then
        # matches the target's own motion closely enough to keep following it.
        e = t - x
        dd = e - d1
        if -j <= dd - d2 <= j:
            r1 = e - vt
            r2 = dd - at
            if -small <= r1 <= small and -j <= r1 + r2 <= j:
                return dd, e, t
        # Otherwise close in, time-optimally: relative to the target moving on at its own speed
        # (fed forward only while plausible: no jump in it), pick the second difference whose
        # braking manoeuvre comes to rest on the target. The candidates span the fastest change
        # that does not overshoot the rate cap either way (B applied to the speed error).
        vcap = self._vcap[axis]
        if not (-2.0 * self._a <= at <= 2.0 * self._a and -vcap <= vt <= vcap):
            vt = 0.0
        brake = self._brake
        hi = brake(d1 - vcap, d2)
        lo = brake(d1 + vcap, d2)
        base = x + d1 - t
        rest = self._rest_offset  # where braking after a candidate nd2 ends, relative to the target

        f_hi = rest(base + hi, d1 + hi - vt, hi)
        if f_hi <= 0.0:
            best = hi
        else:
            f_lo = rest(base + lo, d1 + lo - vt, lo)
            if f_lo >= 0.0:
                best = lo
            else:
                if vt == 0.0:
                    # Braking comes to rest at the stored stop point: a free bracket point.
                    b = brake(d1, d2)
                    f_b = self._stop[axis] - t
                    if lo < b < hi:
                        if f_b > 0.0:
                            hi, f_hi = b, f_b
                        elif f_b < 0.0:
                            lo, f_lo = b, f_b
                        else:
                            lo = hi = b
                # Regula falsi (Illinois) on the bracket; keep the end on the near side.
                side = 0
                for _ in range(_SECANT):
                    if not lo < hi:
                        break
                    mid = lo + (hi - lo) * (-f_lo) / (f_hi - f_lo)
                    if not lo < mid < hi:
                        break
                    f_mid = rest(base + mid, d1 + mid - vt, mid)
                    if f_mid > 0.0:
                        hi, f_hi = mid, f_mid
                        if side > 0:
                            f_lo *= 0.5
                        side = 1
                    elif f_mid < 0.0:
                        lo, f_lo = mid, f_mid
                        if side < 0:
                            f_hi *= 0.5
                        side = -1
                    else:
                        lo = hi = mid
                        break
                if vt == 0.0 and x < t:
                    best = lo
                elif vt == 0.0 and x > t:
                    best = hi
                else:
                    best = lo if -f_lo < f_hi else hi
        nd1 = d1 + best
        return best, nd1, x + nd1

    def _along(self, axis: int, nd2: float) -> tuple[float, float, float, _Summary | None]:
        """The new frame for second difference ``nd2`` and its braking-path summary (None: unsafe)."""
        nd1 = self._d1[axis] + nd2
        nx = self._x[axis] + nd1
        return nd2, nd1, nx, self._path(axis, nx, nd1, nd2)

    def step(self, target: SeatPose, *, contain: bool = True) -> SeatPose:
        """Advance one frame towards ``target``; returns the limited pose to emit.

        ``contain``: keep the output inside the corridor (never past what was asked). False for
        a smooth reference generated on this side (soft start, park ramps), which never overshoots
        its own goal and is then followed exactly, at its own sub-threshold acceleration."""
        if not (math.isfinite(target[0]) and math.isfinite(target[1]) and math.isfinite(target[2])):
            target = self._target  # defensive: the gate already refuses these; hold the last one
        goal = self.region.clamp(target)
        prev, vt_prev = self._target, self._vt
        vt = [goal[0] - prev[0], goal[1] - prev[1], goal[2] - prev[2]]
        self._target = goal
        self._vt = vt
        x, d1 = self._x, self._d1
        # The corridor: nothing may go beyond the hull of the current braking path (already
        # committed) and the new target, so the output never passes anything it was asked for.
        # The braking step's path is a tail of the current one, so it always fits.
        blo, bhi, lo_box, hi_box = self._blo, self._bhi, self._lo, self._hi
        for axis in range(3):
            g = goal[axis]
            lo = self._pmin[axis] if self._pmin[axis] < g else g
            hi = self._pmax[axis] if self._pmax[axis] > g else g
            blo[axis] = lo if contain and lo > lo_box[axis] else lo_box[axis]
            bhi[axis] = hi if contain and hi < hi_box[axis] else hi_box[axis]
        chosen: list[_Frame] = []
        brakes: list[float] = []
        for axis in range(3):
            b = self._brake(d1[axis], self._d2[axis])
            brakes.append(b)
            # Braking needs no check: its path is the tail of the current one (module docstring).
            if goal[axis] == self._stop[axis] and vt[axis] == 0.0:
                # Holding where braking ends: brake (exact controlled stop).
                chosen.append((b, d1[axis] + b, x[axis] + (d1[axis] + b), self._summary(axis)))
                continue
            nd2, nd1, nx = self._propose(axis, goal[axis], vt[axis], vt[axis] - vt_prev[axis])
            summary = self._path(axis, nx, nd1, nd2)
            if summary is None and vt[axis] != 0.0:
                # Following the target's motion would carry the output past it if it stopped
                # now: close in on where it is instead (rests on it, inside the corridor).
                nd2, nd1, nx = self._propose(axis, goal[axis], 0.0, 0.0)
                summary = self._path(axis, nx, nd1, nd2)
            if summary is not None:
                chosen.append((nd2, nd1, nx, summary))
                continue
            best = (b, d1[axis] + b, x[axis] + (d1[axis] + b), self._summary(axis))  # braking: λ = 0
            lo, hi = 0.0, 1.0
            for _ in range(_BISECT):
                mid = 0.5 * (lo + hi)
                cand = self._along(axis, b + mid * (nd2 - b))
                if cand[3] is None:
                    hi = mid
                else:
                    lo = mid
                    best = (cand[0], cand[1], cand[2], cand[3])
            chosen.append(best)
        # Pitch and roll share the front motors: the braking paths' worst |x| and |d1| must fit the
        # front travel and the motor speed together. Else first hold back one axis towards
        # braking (the other keeps its candidate); if neither works, both jointly. λ = 0 of the
        # joint scaling is braking on both, which is always safe.
        if not self._front_ok(chosen[0][3], chosen[1][3]):
            fallbacks = (
                (brakes[0], d1[0] + brakes[0], x[0] + (d1[0] + brakes[0]), self._summary(0)),
                (brakes[1], d1[1] + brakes[1], x[1] + (d1[1] + brakes[1]), self._summary(1)),
            )
            best_lam = -1.0
            best_pr = [fallbacks[0], fallbacks[1]]
            for held in (0, 1):
                pair = [chosen[0], chosen[1]]
                pair[held] = fallbacks[held]
                if not self._front_ok(pair[0][3], pair[1][3]):
                    continue  # even braking this axis alone does not make room
                lam, entry = self._scale_front([held], brakes, chosen, pair)
                if lam > best_lam:
                    best_lam, best_pr = lam, entry
            if best_lam < 0.0:
                best_lam, best_pr = self._scale_front([0, 1], brakes, chosen, [fallbacks[0], fallbacks[1]])
            chosen[0], chosen[1] = best_pr[0], best_pr[1]
        for axis in range(3):
            nd2, nd1, nx, (reach, peak, stop, pmin, pmax) = chosen[axis]
            self._d2[axis] = nd2
            self._d1[axis] = nd1
            self._x[axis] = nx
            self._reach[axis] = reach
            self._peak[axis] = peak
            self._stop[axis] = stop
            self._pmin[axis] = pmin
            self._pmax[axis] = pmax
        self.output = pose = SeatPose(self._x[0], self._x[1], self._x[2])
        err = SeatPose(goal[0] - pose[0], goal[1] - pose[1], goal[2] - pose[2])
        self.tracking_error = err
        peak_err = self.peak_tracking_error
        off = False
        for axis in range(3):
            e = abs(err[axis])
            if e > peak_err[axis]:
                peak_err[axis] = e
            if e > LAG_REPORT_RAD:
                off = True
        self.frames += 1
        if off:
            self.frames_off += 1
        return pose

    def _summary(self, axis: int) -> _Summary:
        return self._reach[axis], self._peak[axis], self._stop[axis], self._pmin[axis], self._pmax[axis]

    def _front_ok(self, pitch: _Summary, roll: _Summary) -> bool:
        g = self.geometry
        return (
            g.pitch_gain * pitch[0] + g.roll_gain * roll[0] <= self.region.front_travel
            and g.pitch_gain * pitch[1] + g.roll_gain * roll[1] <= self._motor_step
        )

    def _scale_front(
        self, axes: list[int], brakes: list[float], chosen: list[_Frame], safe: list[_Frame]
    ) -> tuple[float, list[_Frame]]:
        """Bisect λ for ``axes`` (jerk from braking, λ = 0, to the candidate, λ = 1); the other of
        pitch/roll keeps ``chosen``. ``safe`` is the λ = 0 pair, known to pass. Largest safe λ found."""
        best = (0.0, safe)
        lo, hi = 0.0, 1.0
        for _ in range(_BISECT):
            mid = 0.5 * (lo + hi)
            pair = [chosen[0], chosen[1]]
            ok = True
            for axis in axes:
                c = self._along(axis, brakes[axis] + mid * (chosen[axis][0] - brakes[axis]))
                if c[3] is None:
                    ok = False
                    break
                pair[axis] = (c[0], c[1], c[2], c[3])
            if ok and self._front_ok(pair[0][3], pair[1][3]):
                lo = mid
                best = (mid, pair)
            else:
                hi = mid
        return best


# ---------------------------------------------------------------------------------------------
# Slow reference for soft start and park


class Ramp:
    """Vector rate- and acceleration-limited reference (soft start, park), radians.

    The velocity is always a vector along the remaining path and its norm is limited, so every
    axis's rate and acceleration are below the limits; from rest towards a fixed target the path is
    a straight line (stays inside the convex envelope).
    """

    __slots__ = ("pos", "vel")

    def __init__(self, start: SeatPose = NEUTRAL) -> None:
        self.pos: list[float] = list(start)
        self.vel: list[float] = [0.0, 0.0, 0.0]

    def reset(self, start: SeatPose) -> None:
        self.pos = list(start)
        self.vel = [0.0, 0.0, 0.0]

    @property
    def pose(self) -> SeatPose:
        return SeatPose(self.pos[0], self.pos[1], self.pos[2])

    def distance(self, target: SeatPose) -> float:
        p = self.pos
        return math.sqrt((target[0] - p[0]) ** 2 + (target[1] - p[1]) ** 2 + (target[2] - p[2]) ** 2)

    @property
    def speed(self) -> float:
        v = self.vel
        return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])

    def step(
        self,
        target: SeatPose,
        rate_max: float,
        accel_max: float,
        dt: float,
        target_velocity: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> SeatPose:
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
# The chain: gate → clamp → limit, the one the platform's safety controller runs


class Envelope:
    """Gate → clamp → limit. :meth:`accept` gates a command and clamps it into ``C`` as the
    target (a refused one leaves the target as it was); :meth:`limit` emits one frame towards a
    reference (the target while following; a ramp's pose in soft start and park)."""

    __slots__ = ("gate", "limiter", "limits", "region", "target")

    def __init__(self, limits: EnvelopeLimits, geometry: Geometry, start: SeatPose = NEUTRAL):
        self.limits = limits
        self.gate = CommandGate(limits)
        self.limiter = MotionLimiter(limits, geometry, start)
        self.region = self.limiter.region
        self.target: SeatPose | None = None  # the last accepted command, clamped (None: none since reset)

    def accept(self, now_ns: int, command: PoseCommand) -> RejectReason | None:
        reason = self.gate.check(now_ns, command)
        if reason is None:
            self.target = self.region.clamp(command.pose)
        return reason

    def limit(self, reference: SeatPose, *, contain: bool = True) -> SeatPose:
        return self.limiter.step(reference, contain=contain)

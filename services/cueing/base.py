"""The cueing plugin interface and the building blocks the algorithms share.

An algorithm is a :class:`CueingAlgorithm`: built from its own parameters (a :class:`AlgorithmParams`
dataclass, validated like every service parameter) and the platform's :class:`PlatformLimits`, it is
primed once (:meth:`CueingAlgorithm.prime`) and then stepped once per physics frame
(:meth:`CueingAlgorithm.step`). It never sees the bus or a clock: ``dt`` is simulated time.

Sign conventions are the bus's (``common/messages/platform.py`` and ``vehicle.py``):

- vehicle body axes x forward, y left, z up; ``yaw_rate`` positive = turning left;
- platform pitch positive = nose up, roll positive = right side down, yaw positive = left.

Tilting the seat lets gravity stand in for a sustained acceleration. With these conventions both
tilt cues are *positive gains*: a forward acceleration (a_x > 0) pitches nose-up so the driver is
pressed into the seat back; braking pitches nose-down so the driver hangs in the belt; a left turn
(centripetal a_y > 0) rolls right side down, toward the outside of the curve, so gravity pushes the
driver outward like the centrifugal force. The tilt that renders a specific force f is asin(f/g).

Limits are soft: :func:`soft_limit` is the identity up to a knee and then bends with a tanh into the
limit, so a cue near the edge flattens out instead of hitting a hard stop (a hard clip makes a
jolt the driver feels). Its slope is never above 1, so it never makes a motion faster.
"""

from __future__ import annotations

import functools
import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

from drivesim.common.config import Params
from drivesim.common.messages import Pose, VehicleState
from drivesim.common.plugins import load_class

GRAVITY = 9.80665  # m/s²

# How far into the soft region (fraction of the remaining headroom) an internal state may go. Beyond
# this the output is pinned at the limit anyway; stopping there keeps integrators from winding up,
# so a cue that left the limit returns without a dead time.
HEADROOM_USED = 0.99

# Inputs are clipped to what a car can physically do before any arithmetic, so a bogus frame (or a
# crash spike from velocity differencing) cannot overflow a filter. A crash still saturates the cue.
MAX_ACCELERATION = 100.0  # m/s², about 10 g
MAX_SPEED = 150.0  # m/s
MAX_YAW_RATE = 10.0  # rad/s
MAX_ROAD_ANGLE = 0.5  # rad, about 27°


def clip(value: float, bound: float) -> float:
    """``value`` limited to ±``bound``; a non-finite value counts as 0 (no cue rather than NaN)."""
    if not math.isfinite(value):
        return 0.0
    # max(-bound, min(bound, value)) without the two calls (ten a frame): same result.
    value = value if value < bound else bound
    return value if value > -bound else -bound


# ---------------------------------------------------------------- soft limits


def _soft_side(x: float, limit: float, knee: float) -> float:
    start = knee * limit
    if x <= start:
        return x
    width = limit - start
    return min(limit, start + width * math.tanh((x - start) / width))  # min: rounding at tanh = 1


def _inverse_side(y: float, limit: float, knee: float) -> float:
    start = knee * limit
    if y <= start:
        return y
    width = limit - start
    return start + width * math.atanh(min((y - start) / width, HEADROOM_USED))


def soft_limit(x: float, lo: float, hi: float, knee: float) -> float:
    """Identity on [knee·lo, knee·hi], then a tanh bend that approaches ``lo`` / ``hi`` and never
    passes them. ``lo < 0 < hi``; ``knee`` in [0, 1): 0 = tanh all the way from centre."""
    if x >= 0.0:
        return _soft_side(x, hi, knee)
    return -_soft_side(-x, -lo, knee)


@dataclass(frozen=True)
class AxisLimit:
    """One axis of the platform: soft limits ``lo`` < 0 < ``hi`` (rad) with a knee fraction."""

    lo: float
    hi: float
    knee: float

    def soft(self, x: float) -> float:
        return soft_limit(x, self.lo, self.hi, self.knee)

    def inverse(self, y: float) -> float:
        """The input that :meth:`soft` maps to ``y`` (clamped to the usable headroom), for priming."""
        if y >= 0.0:
            return _inverse_side(y, self.hi, self.knee)
        return -_inverse_side(-y, -self.lo, self.knee)

    @functools.cached_property
    def raw_lo(self) -> float:
        """The most negative internal value worth holding (its output is 99 % into the headroom)."""
        return -_inverse_side(math.inf, -self.lo, self.knee)

    @functools.cached_property
    def raw_hi(self) -> float:
        return _inverse_side(math.inf, self.hi, self.knee)

    def bound(self, x: float) -> float:
        """Keep an internal state within [raw_lo, raw_hi] (anti-windup); three times a frame, so
        the bounds are computed once per limit and max/min written out (the same result)."""
        hi, lo = self.raw_hi, self.raw_lo
        x = x if x < hi else hi
        return x if x > lo else lo


@dataclass(frozen=True)
class PlatformLimits:
    """The platform's envelope, rad. Defaults: the DOFreality H3 per the paper (pitch −4.4…+6.6°,
    roll ±9°, yaw ±10°; which pitch side is +6.6° is unverified on the rig)."""

    pitch: AxisLimit
    roll: AxisLimit
    yaw: AxisLimit

    @classmethod
    def from_degrees(
        cls,
        pitch_min: float = -4.4,
        pitch_max: float = 6.6,
        roll: float = 9.0,
        yaw: float = 10.0,
        knee: float = 0.8,
    ) -> PlatformLimits:
        r = math.radians
        return cls(
            AxisLimit(r(pitch_min), r(pitch_max), knee),
            AxisLimit(-r(roll), r(roll), knee),
            AxisLimit(-r(yaw), r(yaw), knee),
        )

    def soft(self, pitch: float, roll: float, yaw: float) -> Pose:
        return Pose(pitch=self.pitch.soft(pitch), roll=self.roll.soft(roll), yaw=self.yaw.soft(yaw))

    def inverse(self, pose: Pose) -> tuple[float, float, float]:
        return self.pitch.inverse(pose.pitch), self.roll.inverse(pose.roll), self.yaw.inverse(pose.yaw)


# ---------------------------------------------------------------- filters


def approach_zero(value: float, dt: float, time_constant: float, max_rate: float) -> float:
    """Move ``value`` toward 0 exponentially (``time_constant``) but never faster than ``max_rate``:
    a smooth return near centre that stays below a perception threshold far from it."""
    step = value * (1.0 - math.exp(-dt / time_constant))
    cap = max_rate * dt
    step = step if step < cap else cap  # max(-cap, min(cap, step)), written out (three a frame)
    return value - (step if step > -cap else -cap)


class FirstOrderHighPass:
    """y = τs/(τs + 1)·u, discretised exactly for a piecewise-constant input change."""

    def __init__(self, time_constant: float) -> None:
        self.time_constant = time_constant
        self.y = 0.0
        self.u_prev = 0.0

    def prime(self, u: float) -> None:
        """Steady state at input ``u``: output 0, no onset kick from a constant input."""
        self.u_prev = u
        self.y = 0.0

    def step(self, u: float, dt: float) -> float:
        self.y = math.exp(-dt / self.time_constant) * (self.y + u - self.u_prev)
        self.u_prev = u
        return self.y


class SecondOrder:
    """x'' + 2ζω x' + ω² x = gain·u as a state-space system discretised by Tustin (bilinear), which is
    stable for any dt and keeps the physical states (x, x') meaningful when dt varies.

    - low-pass: gain = ω², output x (unit DC gain);
    - angle high-pass from a rate: gain = 1, output x' = s/(s² + 2ζωs + ω²)·u, i.e. the 2nd-order
      high-pass s²/(s² + 2ζωs + ω²) applied to the integrated rate u/s.
    """

    def __init__(self, omega: float, zeta: float, gain: float) -> None:
        self.omega = omega
        self.zeta = zeta
        self.gain = gain
        self.x = 0.0
        self.v = 0.0
        self.u_prev = 0.0

    def prime(self, u: float) -> None:
        """Steady state for a constant input ``u``."""
        self.x = self.gain * u / self.omega**2
        self.v = 0.0
        self.u_prev = u

    def step(self, u: float, dt: float) -> None:
        w2, c, h = self.omega**2, 2.0 * self.zeta * self.omega, dt / 2.0
        # (I − A h) x⁺ = (I + A h) x + B h (u + u_prev),  A = [[0, 1], [−ω², −2ζω]],  B = [0, gain]
        r0 = self.x + h * self.v
        r1 = -w2 * h * self.x + (1.0 - c * h) * self.v + self.gain * h * (u + self.u_prev)
        det = 1.0 + c * h + w2 * h * h
        self.x = ((1.0 + c * h) * r0 + h * r1) / det
        self.v = (-w2 * h * r0 + r1) / det
        self.u_prev = u


class TiltTracker:
    """Follows a target angle with a rate limit and an acceleration limit, braking in time so it
    does not overshoot: the rate limit is what keeps tilt coordination below the canals' threshold,
    the acceleration limit what keeps the lever-arm false cue at the head small."""

    def __init__(self, max_rate: float, max_accel: float) -> None:
        self.max_rate = max_rate
        self.max_accel = max_accel
        self.angle = 0.0
        self.rate = 0.0

    def prime(self, angle: float) -> None:
        self.angle = angle
        self.rate = 0.0

    def step(self, target: float, dt: float) -> float:
        error = target - self.angle
        # The fastest rate from which we can still stop at the target in whole steps (v·dt/2 + v²/2a
        # = gap), capped by the rate limit and by what closes the gap within this step.
        a = self.max_accel
        stoppable = a * (math.sqrt(dt * dt / 4.0 + 2.0 * abs(error) / a) - dt / 2.0)
        wanted = math.copysign(min(self.max_rate, stoppable, abs(error) / dt), error)
        dv = self.max_accel * dt
        self.rate = max(-self.max_rate, min(self.max_rate, self.rate + max(-dv, min(dv, wanted - self.rate))))
        self.angle += self.rate * dt
        return self.angle


# ---------------------------------------------------------------- the plugin interface


@dataclass
class AlgorithmParams(Params):
    """Base of an algorithm's parameters: fields declared with :func:`drivesim.common.config.param`
    (default, doc, unit, bounds), validated by ``from_mapping``; cross-field rules in ``check``."""


class CueingAlgorithm(ABC):
    """One motion-cueing algorithm. Subclasses set ``name`` and ``params_type``."""

    name: ClassVar[str] = ""
    params_type: ClassVar[type[AlgorithmParams]] = AlgorithmParams

    def __init__(self, params: AlgorithmParams, limits: PlatformLimits) -> None:
        self.params = params
        self.limits = limits

    @abstractmethod
    def prime(self, recent_states: Sequence[VehicleState], delivered_pose: Pose) -> None:
        """Start bumplessly: set the filters as if they had been running on ``recent_states``
        (oldest first; may be empty) and make the next output start at ``delivered_pose``."""

    @abstractmethod
    def step(self, state: VehicleState, dt: float) -> Pose:
        """The pose for this frame; ``dt`` (> 0) is the simulated time since the previous frame."""

    def detail(self) -> dict[str, Any]:
        """Internal signals worth showing in status (e.g. the tilt channel alone)."""
        return {}


ALGORITHMS: dict[str, str] = {
    "study": "drivesim.services.cueing.study:StudyCueing",
    "classical": "drivesim.services.cueing.classical:ClassicalWashout",
}


def load_algorithm(name: str) -> type[CueingAlgorithm]:
    """A registered algorithm name, or ``module:Class`` of a lab's own plugin, to its class."""
    # mypy refuses an abstract class for type[T] (python/mypy#4717); load_class only checks
    # issubclass against it and returns a concrete subclass.
    return load_class(name, ALGORITHMS, CueingAlgorithm, "cueing algorithm")  # type: ignore[type-abstract]


def last_or_none(states: Sequence[VehicleState]) -> VehicleState | None:
    return states[-1] if states else None


def body_rate(previous: float, current: float, dt: float) -> float:
    """Rate of an angle from two samples, bounded (a reset teleports the car)."""
    return clip((current - previous) / dt, MAX_YAW_RATE) if dt > 0 else 0.0

"""``study``: the reference paper's custom cueing algorithm (Pak & Maoz).

The paper low-passes throttle and brake *before* the physics (the input service does that here), so
the simulated car itself accelerates smoothly, and then renders the simulated accelerations without
any filtering, so the seat moves in step with what the headset shows:

- pitch = pitch_gain · a_x / g + grade_gain · road_pitch
  (a_x > 0, speeding up → nose up, pressed into the seat back; braking → nose down, into the belt;
  an incline → nose up with the road)
- roll = (lateral_gain · (a_y − v_x·r) + centrifugal_gain · v_x·r) / g
  (the change of body-frame lateral velocity plus the centrifugal term from speed and yaw rate, as
  the paper computed them; a left turn → right side down, toward the outside of the curve. With
  equal gains this is gain · a_y.)
- yaw: a washout. The yaw rate r (positive = turning left → yaw left) goes through a first-order
  high-pass (τ = yaw_highpass_s) and is integrated, so a turn gives a yaw onset that fades; the
  angle is pulled back to centre all the time, exponentially near centre (yaw_centring_s) and never
  faster than yaw_centring_rate_deg_s, below the ≈ 1.5 deg/s yaw threshold (Benson 1989).

Gains are fractions of the gravity tilt: pitch_gain = 1 would tilt (to small angles) as far as
gravity needs to render the whole acceleration. Every channel then passes the soft platform limit.

Priming: the yaw high-pass starts in steady state at the current yaw rate and the yaw angle at the
delivered yaw; pitch and roll, which have no state, start at the delivered pose through an offset
that fades (time constant blend_s, at most blend_rate_deg_s), so taking over is bumpless.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from drivesim.common.config import param
from drivesim.common.messages import Pose, VehicleState
from drivesim.services.cueing.base import (
    GRAVITY,
    MAX_ACCELERATION,
    MAX_ROAD_ANGLE,
    MAX_SPEED,
    MAX_YAW_RATE,
    AlgorithmParams,
    CueingAlgorithm,
    FirstOrderHighPass,
    PlatformLimits,
    approach_zero,
    clip,
    last_or_none,
)


@dataclass
class StudyParams(AlgorithmParams):
    pitch_gain: float = param(
        0.2, "pitch per longitudinal acceleration, as a fraction of the gravity tilt", min=0, max=2
    )
    lateral_gain: float = param(
        0.2, "roll per body-frame lateral acceleration a_y − v_x·r, as a fraction of the gravity tilt", min=0, max=2
    )
    centrifugal_gain: float = param(
        0.2, "roll per centrifugal acceleration v_x·r, as a fraction of the gravity tilt", min=0, max=2
    )
    grade_gain: float = param(1.0, "share of the road grade passed through to pitch (0 = off)", min=0, max=1)
    yaw_gain: float = param(0.5, "yaw rate scale into the washout", min=0, max=2)
    yaw_highpass_s: float = param(2.0, "time constant of the high-pass on yaw rate", unit="s", min=0.05, max=60)
    yaw_centring_rate_deg_s: float = param(
        1.0, "fastest return of yaw to centre; below the 1.5 deg/s yaw threshold", unit="deg/s", min=0.05, max=5
    )
    yaw_centring_s: float = param(
        3.0, "time constant of the return to centre near centre (smooth, no chatter)", unit="s", min=0.1, max=120
    )
    blend_s: float = param(1.0, "after priming: time constant of the fade to the algorithm's pose", unit="s", min=0.05)
    blend_rate_deg_s: float = param(
        2.0, "after priming: fastest fade of the offset (sub-threshold)", unit="deg/s", min=0.05, max=20
    )


def _inputs(state: VehicleState) -> tuple[float, float, float, float, float]:
    """Longitudinal acceleration, roll-driving lateral acceleration parts, yaw rate and grade, bounded."""
    ax = clip(state.ax, MAX_ACCELERATION)
    vx = clip(state.vx, MAX_SPEED)
    r = clip(state.yaw_rate, MAX_YAW_RATE)
    centrifugal = vx * r
    local_lateral = clip(state.ay, MAX_ACCELERATION) - centrifugal
    return ax, local_lateral, centrifugal, r, clip(state.road_pitch, MAX_ROAD_ANGLE)


class StudyCueing(CueingAlgorithm):
    name = "study"
    params_type = StudyParams

    def __init__(self, params: AlgorithmParams, limits: PlatformLimits) -> None:
        super().__init__(params, limits)
        assert isinstance(params, StudyParams)
        self.p = params
        self.yaw_highpass = FirstOrderHighPass(params.yaw_highpass_s)
        self.yaw = 0.0  # internal (pre-soft-limit) yaw, rad
        self.pitch_offset = 0.0  # priming offsets, pre-soft-limit, rad
        self.roll_offset = 0.0
        self._raw = (0.0, 0.0)

    def _direct(self, state: VehicleState | None) -> tuple[float, float]:
        """Unfiltered pitch and roll before the soft limit, rad."""
        if state is None:
            return 0.0, 0.0
        return self._direct_of(_inputs(state))

    def _direct_of(self, inputs: tuple[float, float, float, float, float]) -> tuple[float, float]:
        p = self.p
        ax, local_lateral, centrifugal, _r, grade = inputs
        pitch = p.pitch_gain * ax / GRAVITY + p.grade_gain * grade
        roll = (p.lateral_gain * local_lateral + p.centrifugal_gain * centrifugal) / GRAVITY
        return pitch, roll

    def prime(self, recent_states: Sequence[VehicleState], delivered_pose: Pose) -> None:
        last = last_or_none(recent_states)
        r = _inputs(last)[3] if last is not None else 0.0
        self.yaw_highpass.prime(self.p.yaw_gain * r)
        pitch_at, roll_at, yaw_at = self.limits.inverse(delivered_pose)
        pitch, roll = self._direct(last)
        self.pitch_offset = pitch_at - pitch
        self.roll_offset = roll_at - roll
        self.yaw = yaw_at

    def step(self, state: VehicleState, dt: float) -> Pose:
        p, lim = self.p, self.limits
        inputs = _inputs(state)
        pitch, roll = self._direct_of(inputs)
        self._raw = (pitch, roll)
        blend_rate = math.radians(p.blend_rate_deg_s)
        self.pitch_offset = approach_zero(self.pitch_offset, dt, p.blend_s, blend_rate)
        self.roll_offset = approach_zero(self.roll_offset, dt, p.blend_s, blend_rate)

        r = inputs[3]
        yaw = self.yaw + self.yaw_highpass.step(p.yaw_gain * r, dt) * dt
        yaw = approach_zero(yaw, dt, p.yaw_centring_s, math.radians(p.yaw_centring_rate_deg_s))
        self.yaw = lim.yaw.bound(yaw)
        return lim.soft(lim.pitch.bound(pitch + self.pitch_offset), lim.roll.bound(roll + self.roll_offset), self.yaw)

    def detail(self) -> dict[str, Any]:
        return {
            "pitch_direct": self._raw[0],
            "roll_direct": self._raw[1],
            "yaw_highpass_rate": self.yaw_highpass.y,
            "prime_offset": [self.pitch_offset, self.roll_offset],
        }

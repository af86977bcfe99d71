"""``classical``: the classical washout (Reid & Nahon lineage) reduced to a rotation-only platform.

A 3-DOF seat has no surge or sway, so of the classical structure only tilt coordination (channel B)
and the rotational high-pass (channel C) remain (docs/cueing.md has the diagram and the reasons for
each default):

- scale and limit: f_x = softlimit(scale_x · a_x) + grade_gain · g·sin(road_pitch),
  f_y = softlimit(scale_y · a_y), the soft limit at ±specific_force_limit;
- tilt coordination: a 2nd-order low-pass (ω = tilt_lowpass_omega, ζ = tilt_lowpass_zeta) keeps the
  sustained part, θ = asin(f_x,LP / g), φ = asin(f_y,LP / g), then a tracker limits the tilt rate to
  tilt_rate_limit_deg_s (≈ 3 deg/s, below which a slow tilt is felt as acceleration, not rotation)
  and the tilt acceleration to tilt_accel_limit_deg_s2 (the lever-arm false cue at the head);
- rotational high-pass on body pitch and roll rate (the car's own rotation; here the road's):
  angle = s²/(s² + 2ζωs + ω²) · (rate / s);
- yaw: the same 2nd-order high-pass on yaw rate, then a return to centre no faster than
  yaw_centring_rate_deg_s (the high-pass alone returns at ≈ 0.135·r, which a sharp curve makes
  perceptible) and an onset no faster than yaw_rate_limit_deg_s;
- pitch = softlimit(θ + θ_hp), roll = softlimit(φ + φ_hp), yaw = softlimit(ψ).

Signs (positive gains throughout): speeding up → nose up, braking → nose down, a left turn → roll
right side down (outside of the curve) and a yaw-left onset that washes out.

Priming: the low-passes and high-passes start in steady state at the current inputs and the tilt
trackers and yaw at the delivered pose, so the output starts where the platform is and moves from
there at no more than the tilt-rate limit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from drivesim.common.config import ConfigError, param
from drivesim.common.messages import Pose, VehicleState
from drivesim.services.cueing.base import (
    GRAVITY,
    MAX_ACCELERATION,
    MAX_ROAD_ANGLE,
    MAX_YAW_RATE,
    AlgorithmParams,
    CueingAlgorithm,
    PlatformLimits,
    SecondOrder,
    TiltTracker,
    body_rate,
    clip,
    soft_limit,
)


@dataclass
class ClassicalParams(AlgorithmParams):
    scale_x: float = param(0.5, "longitudinal specific-force scale (drivers prefer 0.4–0.75)", min=0, max=2)
    scale_y: float = param(0.5, "lateral specific-force scale", min=0, max=2)
    specific_force_limit: float = param(
        2.0, "soft limit of the scaled specific force (keeps a crash spike from winding up the low-pass)",
        unit="m/s²", min=0.1, max=9.0,
    )  # fmt: skip
    grade_gain: float = param(1.0, "share of the road grade rendered as pitch (unscaled)", min=0, max=1)
    tilt_lowpass_omega: float = param(0.8, "tilt-coordination low-pass corner", unit="rad/s", min=0.05, max=10)
    tilt_lowpass_zeta: float = param(1.0, "tilt-coordination low-pass damping (1 = no overshoot)", min=0.3, max=3)
    tilt_rate_limit_deg_s: float = param(
        3.0, "tilt-coordination rate limit (Groen & Bles 2004)", unit="deg/s", min=0.1, max=30
    )
    tilt_accel_limit_deg_s2: float = param(
        6.0, "tilt-coordination angular acceleration limit (lever-arm false cue)", unit="deg/s²", min=0.1, max=500
    )
    rotation_gain: float = param(1.0, "body pitch/roll rate scale into the rotational high-pass", min=0, max=2)
    rotation_highpass_omega: float = param(1.0, "rotational high-pass corner", unit="rad/s", min=0.05, max=20)
    rotation_highpass_zeta: float = param(1.0, "rotational high-pass damping", min=0.3, max=3)
    yaw_gain: float = param(0.5, "yaw rate scale into the yaw high-pass", min=0, max=2)
    yaw_highpass_omega: float = param(0.5, "yaw high-pass corner", unit="rad/s", min=0.05, max=20)
    yaw_highpass_zeta: float = param(1.0, "yaw high-pass damping", min=0.3, max=3)
    yaw_centring_rate_deg_s: float = param(
        1.0, "fastest return of yaw toward centre; below the 1.5 deg/s yaw threshold", unit="deg/s", min=0.05, max=20
    )
    yaw_rate_limit_deg_s: float = param(
        30.0, "fastest yaw onset (the H3 motors reach about 80 deg/s)", unit="deg/s", min=1, max=200
    )

    def check(self) -> None:
        if self.yaw_centring_rate_deg_s > self.yaw_rate_limit_deg_s:
            raise ConfigError("must not exceed yaw_rate_limit_deg_s", "yaw_centring_rate_deg_s")


class ClassicalWashout(CueingAlgorithm):
    name = "classical"
    params_type = ClassicalParams

    def __init__(self, params: AlgorithmParams, limits: PlatformLimits) -> None:
        super().__init__(params, limits)
        assert isinstance(params, ClassicalParams)
        p = self.p = params
        rate, accel = math.radians(p.tilt_rate_limit_deg_s), math.radians(p.tilt_accel_limit_deg_s2)
        lp_w, lp_z = p.tilt_lowpass_omega, p.tilt_lowpass_zeta
        self.lowpass_x = SecondOrder(lp_w, lp_z, lp_w**2)
        self.lowpass_y = SecondOrder(lp_w, lp_z, lp_w**2)
        self.tilt_pitch = TiltTracker(rate, accel)
        self.tilt_roll = TiltTracker(rate, accel)
        rot_w, rot_z = p.rotation_highpass_omega, p.rotation_highpass_zeta
        self.rot_pitch = SecondOrder(rot_w, rot_z, 1.0)
        self.rot_roll = SecondOrder(rot_w, rot_z, 1.0)
        self.yaw_highpass = SecondOrder(p.yaw_highpass_omega, p.yaw_highpass_zeta, 1.0)
        self.yaw = 0.0  # internal (pre-soft-limit) yaw after the centring/onset rate limits, rad
        self._road: tuple[float, float] | None = None  # previous road pitch and roll

    def _specific_force(self, state: VehicleState) -> tuple[float, float]:
        p = self.p
        limit = p.specific_force_limit
        fx = soft_limit(p.scale_x * clip(state.ax, MAX_ACCELERATION), -limit, limit, self.limits.pitch.knee)
        fx += p.grade_gain * GRAVITY * math.sin(clip(state.road_pitch, MAX_ROAD_ANGLE))
        fy = soft_limit(p.scale_y * clip(state.ay, MAX_ACCELERATION), -limit, limit, self.limits.roll.knee)
        return fx, fy

    def _body_rates(self, state: VehicleState, dt: float) -> tuple[float, float]:
        road = (clip(state.road_pitch, MAX_ROAD_ANGLE), clip(state.road_roll, MAX_ROAD_ANGLE))
        prev, self._road = self._road, road
        if prev is None:
            return 0.0, 0.0
        g = self.p.rotation_gain
        return g * body_rate(prev[0], road[0], dt), g * body_rate(prev[1], road[1], dt)

    def prime(self, recent_states: Sequence[VehicleState], delivered_pose: Pose) -> None:
        p = self.p
        pitch_rate = roll_rate = fx = fy = r = 0.0
        self._road = None
        if len(recent_states) >= 2:
            prev, last = recent_states[-2], recent_states[-1]
            dt = last.sim_time - prev.sim_time
            if dt > 0:
                self._body_rates(prev, dt)
                pitch_rate, roll_rate = self._body_rates(last, dt)
        if recent_states:
            last = recent_states[-1]
            fx, fy = self._specific_force(last)
            r = clip(last.yaw_rate, MAX_YAW_RATE)
            self._road = (clip(last.road_pitch, MAX_ROAD_ANGLE), clip(last.road_roll, MAX_ROAD_ANGLE))
        self.lowpass_x.prime(fx)
        self.lowpass_y.prime(fy)
        self.rot_pitch.prime(pitch_rate)
        self.rot_roll.prime(roll_rate)
        self.yaw_highpass.prime(p.yaw_gain * r)
        pitch_at, roll_at, self.yaw = self.limits.inverse(delivered_pose)
        self.tilt_pitch.prime(pitch_at)
        self.tilt_roll.prime(roll_at)

    def step(self, state: VehicleState, dt: float) -> Pose:
        p, lim = self.p, self.limits
        fx, fy = self._specific_force(state)
        self.lowpass_x.step(fx, dt)
        self.lowpass_y.step(fy, dt)
        pitch_target = lim.pitch.bound(math.asin(max(-1.0, min(1.0, self.lowpass_x.x / GRAVITY))))
        roll_target = lim.roll.bound(math.asin(max(-1.0, min(1.0, self.lowpass_y.x / GRAVITY))))
        tilt_pitch = self.tilt_pitch.step(pitch_target, dt)
        tilt_roll = self.tilt_roll.step(roll_target, dt)

        pitch_rate, roll_rate = self._body_rates(state, dt)
        self.rot_pitch.step(pitch_rate, dt)
        self.rot_roll.step(roll_rate, dt)

        self.yaw_highpass.step(p.yaw_gain * clip(state.yaw_rate, MAX_YAW_RATE), dt)
        self.yaw = lim.yaw.bound(self._limit_yaw_motion(self.yaw, self.yaw_highpass.v, dt))
        return lim.soft(
            lim.pitch.bound(tilt_pitch + self.rot_pitch.v), lim.roll.bound(tilt_roll + self.rot_roll.v), self.yaw
        )

    def _limit_yaw_motion(self, yaw: float, target: float, dt: float) -> float:
        """Follow the high-passed yaw, returning toward centre no faster than the centring rate."""
        returning = abs(target) < abs(yaw) and target * yaw >= 0.0
        rate = self.p.yaw_centring_rate_deg_s if returning else self.p.yaw_rate_limit_deg_s
        cap = math.radians(rate) * dt
        return yaw + max(-cap, min(cap, target - yaw))

    def detail(self) -> dict[str, Any]:
        return {
            "tilt": [self.tilt_pitch.angle, self.tilt_roll.angle],
            "tilt_rate": [self.tilt_pitch.rate, self.tilt_roll.rate],
            "tilt_target_force": [self.lowpass_x.x, self.lowpass_y.x],
            "rotation_highpass": [self.rot_pitch.v, self.rot_roll.v],
            "yaw_highpass": self.yaw_highpass.v,
        }

"""The scripted driver: an autopilot that follows one lane of the track at a target speed
profile, so the whole stack runs without a person at a wheel.

It reuses the physics package's lane follower (pure pursuit + speed control with curve
preview). Optional human-like imperfection, both on simulated time and a seeded RNG so a run
is repeatable: steering noise (an Ornstein-Uhlenbeck process: smooth, with a set standard
deviation) and a reaction lag (the commands act that much later than the state they answer).
"""

from __future__ import annotations

import collections
import math
import random
from dataclasses import dataclass
from typing import Protocol

from drivesim.common.world.lanefollow import CurveSpeedEnvelope, FollowerState, follow_lane
from drivesim.common.world.track import Track
from drivesim.common.world.vehicle import VehicleParams
from drivesim.services.input.processing import piecewise_linear


@dataclass(frozen=True)
class DriverStyle:
    lane: int = 0
    speed_at_distance: tuple[float, ...] = (0.0,)  # m along the track, ascending
    speeds: tuple[float, ...] = (25.0,)  # m/s, target at each of those distances
    max_lateral_accel: float = 5.0  # m/s², slows for curves
    anticipation_decel: float = 1.0  # m/s², how gently it slows down before a curve
    steering_noise_deg: float = 0.0  # standard deviation of the steering-wheel noise
    noise_time_constant_s: float = 0.5  # how slowly the noise wanders
    reaction_lag_s: float = 0.0
    seed: int = 1


@dataclass(slots=True)
class DriverCommand:  # read-only by convention; one a frame, and a frozen one costs 3x to build
    steering_wheel_angle: float  # rad, positive = left
    throttle: float
    brake: float


class DrivingState(FollowerState, Protocol):
    """What the driver reads: the follower's fields plus simulated time and crash flag."""

    @property
    def sim_time(self) -> float: ...
    @property
    def crashed(self) -> bool: ...


class ScriptedDriver:
    def __init__(self, track: Track, vehicle: VehicleParams, style: DriverStyle) -> None:
        self.track = track
        self.vehicle = vehicle
        self.style = style
        self._envelope = self._build_envelope(style)
        self._rng = random.Random(style.seed)
        self._noise_rad = 0.0
        self._last_time: float | None = None
        self._pending: collections.deque[tuple[float, DriverCommand]] = collections.deque()
        self.command = DriverCommand(0.0, 0.0, 1.0)

    def restyle(self, style: DriverStyle) -> None:
        """New lane, speeds or imperfection; the noise keeps its RNG (so a run stays repeatable)."""
        if (style.max_lateral_accel, style.anticipation_decel) != (
            self.style.max_lateral_accel,
            self.style.anticipation_decel,
        ):
            self._envelope = self._build_envelope(style)
        self.style = style

    def _build_envelope(self, style: DriverStyle) -> CurveSpeedEnvelope | None:
        if style.anticipation_decel <= 0:
            return None  # the short curve preview: brakes when a curve comes in view
        return CurveSpeedEnvelope(self.track, style.max_lateral_accel, style.anticipation_decel)

    def target_speed(self, distance: float) -> float:
        s = self.style
        return piecewise_linear(distance % self.track.length, s.speed_at_distance, s.speeds)

    def observe(self, state: DrivingState) -> DriverCommand:
        """Answer one new vehicle state; returns the command in force now."""
        s = self.style
        dt = 0.0 if self._last_time is None else max(0.0, state.sim_time - self._last_time)
        self._last_time = state.sim_time
        if state.crashed:
            self._pending.clear()
            self.command = DriverCommand(0.0, 0.0, 1.0)
            return self.command
        c = follow_lane(
            self.track,
            state,
            lane=s.lane,
            cruise_speed=self.target_speed(state.distance),
            params=self.vehicle,
            max_lateral_accel=s.max_lateral_accel,
            envelope=self._envelope,
        )
        steer = c.steering_wheel_angle + self._noise(dt)
        self._pending.append((state.sim_time, DriverCommand(steer, c.throttle, c.brake)))
        # Act on the newest command that is at least reaction_lag old.
        while len(self._pending) > 1 and self._pending[1][0] <= state.sim_time - s.reaction_lag_s:
            self._pending.popleft()
        if self._pending[0][0] <= state.sim_time - s.reaction_lag_s:
            self.command = self._pending[0][1]
        return self.command

    def _noise(self, dt: float) -> float:
        s = self.style
        sigma = math.radians(s.steering_noise_deg)
        if sigma <= 0.0 or dt <= 0.0:
            return self._noise_rad if sigma > 0.0 else 0.0
        # Exact OU update: stationary standard deviation sigma, correlation time T.
        decay = math.exp(-dt / s.noise_time_constant_s)
        self._noise_rad = self._noise_rad * decay + sigma * math.sqrt(1.0 - decay * decay) * self._rng.gauss(0.0, 1.0)
        return self._noise_rad

"""A simple lane follower (pure pursuit steering + proportional speed control with curve preview).

Pure functions of the track and the current vehicle state, so tests, benchmarks and the input
service's scripted driver can share them. Not a driver model: just good enough to lap the study
track in a chosen lane at highway speed.
"""

from __future__ import annotations

import math
from typing import Protocol

from drivesim.common.world.track import Track
from drivesim.common.world.vehicle import VehicleControls, VehicleParams


class FollowerState(Protocol):
    """What the follower reads from a state (PhysicsState satisfies it). Read-only properties, so
    a frozen dataclass satisfies it too."""

    @property
    def x(self) -> float: ...
    @property
    def y(self) -> float: ...
    @property
    def heading(self) -> float: ...
    @property
    def speed(self) -> float: ...
    @property
    def distance(self) -> float: ...


def pure_pursuit_steering(
    track: Track,
    state: FollowerState,
    lane: int,
    params: VehicleParams,
    lookahead_time: float = 0.9,
    min_lookahead: float = 8.0,
) -> float:
    """Steering-wheel angle (rad) that steers the rear axle onto the lane centre ``lookahead`` ahead."""
    # Once a frame for the scripted driver: max/min of two floats are written out (same results).
    lookahead = lookahead_time * state.speed
    lookahead = lookahead if lookahead > min_lookahead else min_lookahead
    tx, ty = track.point(state.distance + lookahead, track.lane_centre_offset(lane))
    c, s = math.cos(state.heading), math.sin(state.heading)
    rear_x = state.x - params.cg_to_rear * c
    rear_y = state.y - params.cg_to_rear * s
    dx, dy = tx - rear_x, ty - rear_y
    local_x = dx * c + dy * s
    local_y = -dx * s + dy * c
    dist2 = local_x * local_x + local_y * local_y
    dist2 = 1.0 if dist2 < 1.0 else dist2
    road_wheel = math.atan(2.0 * params.wheelbase * local_y / dist2)
    limit = params.max_road_wheel_angle
    road_wheel = road_wheel if road_wheel < limit else limit
    return (road_wheel if road_wheel > -limit else -limit) * params.steering_ratio


def target_speed_ahead(
    track: Track,
    distance: float,
    speed: float,
    cruise_speed: float,
    max_lateral_accel: float = 5.0,
    preview_time: float = 4.0,
) -> float:
    """Cruise speed, lowered so that the sharpest curvature within the preview stays under
    ``max_lateral_accel``."""
    horizon = max(30.0, preview_time * speed)
    kappa = 0.0
    for i in range(9):
        kappa = max(kappa, abs(track.at(distance + horizon * i / 8).curvature))
    if kappa < 1e-6:
        return cruise_speed
    return min(cruise_speed, math.sqrt(max_lateral_accel / kappa))


class CurveSpeedEnvelope:
    """The fastest speed at each point of a lap from which the car can still slow to every curve's
    speed ahead at no more than ``decel``: v(s)² = min over s' ≥ s of v_curve(s')² + 2·decel·(s' − s),
    a curve's speed keeping its lateral acceleration under ``max_lateral_accel``.

    Built once per track (one backward pass over a grid of ``spacing``, twice round the loop so
    the curves after the line count), then read by interpolation: continuous in s, so the target
    speed, the throttle and the pitch cue ∝ a_x fall smoothly as a curve comes closer. (A preview
    of a few samples stepped the target when a curve came within it: a throttle step, and a pitch
    ramp with a corner the seat could not follow within 0.5°.)
    """

    def __init__(self, track: Track, max_lateral_accel: float, decel: float, spacing: float = 2.0) -> None:
        if max_lateral_accel <= 0 or decel <= 0 or spacing <= 0:
            raise ValueError("max_lateral_accel, decel and spacing must be > 0")
        self.length = track.length
        n = max(2, math.ceil(track.length / spacing))
        self.spacing = track.length / n
        curve_v2 = []
        for i in range(n):
            kappa = abs(track.at(i * self.spacing).curvature)
            curve_v2.append(max_lateral_accel / kappa if kappa > 1e-9 else math.inf)
        step_v2 = 2.0 * decel * self.spacing
        envelope = list(curve_v2)
        ahead = math.inf
        for k in range(2 * n - 1, -1, -1):  # backwards, twice round the loop
            i = k % n
            ahead = min(curve_v2[i], ahead + step_v2)
            envelope[i] = min(envelope[i], ahead)
        self._v2 = envelope

    def speed(self, distance: float) -> float:
        """The envelope's speed at ``distance`` along the lap (m/s; inf on a lap without curves)."""
        x = (distance % self.length) / self.spacing
        i = int(x)
        n = len(self._v2)
        a, b = self._v2[i % n], self._v2[(i + 1) % n]
        if math.isinf(a) or math.isinf(b):
            return math.sqrt(min(a, b))
        return math.sqrt(a + (b - a) * (x - i))


def follow_lane(
    track: Track,
    state: FollowerState,
    lane: int = 0,
    cruise_speed: float = 25.0,
    params: VehicleParams | None = None,
    max_lateral_accel: float = 5.0,
    speed_gain: float = 0.3,
    envelope: CurveSpeedEnvelope | None = None,
) -> VehicleControls:
    """Controls for one frame: follow ``lane`` at up to ``cruise_speed`` m/s in Drive; slowing for
    curves along ``envelope`` when given, else by the short curve preview."""
    params = params or VehicleParams()
    steer = pure_pursuit_steering(track, state, lane, params)
    if envelope is not None:
        target = min(cruise_speed, envelope.speed(state.distance))
    else:
        target = target_speed_ahead(track, state.distance, state.speed, cruise_speed, max_lateral_accel)
    # Feed-forward of 0.2 roughly holds highway speed; the proportional term does the rest.
    u = 0.2 + speed_gain * (target - state.speed)
    throttle = 0.0 if u < 0.0 else u
    throttle = 1.0 if throttle > 1.0 else throttle
    brake = -0.5 * u
    brake = 0.0 if brake < 0.0 else brake
    brake = 1.0 if brake > 1.0 else brake
    return VehicleControls(steering_wheel_angle=steer, throttle=throttle, brake=brake, gear_selector="D")

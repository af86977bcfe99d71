"""PhysicsCore: the pure, deterministic heart of the physics service.

It owns a track and a vehicle and advances both by one frame per ``step(controls, dt)``. Time is
injected (``dt``); there is no wall clock and no randomness, so the same inputs give bit-identical
states (lockstep replay). The bus shell calls ``step`` at the frame deadline and publishes the
returned state and events.

Outputs, per frame (body axes x forward, y left, z up; road pitch positive nose-up):

* ``ax, ay`` — horizontal acceleration from the change of world velocity over the frame, expressed in
  the car's yaw axes (as the study did: (v_k − v_{k−1})/dt; includes the centripetal term, so steady
  cornering gives a_y = v²/R); ``az`` — from the change of vertical velocity (speed along the road ×
  grade), so vertical curves show up. All three are then rotated into the pitched body frame.
* ``fx, fy, fz`` — specific force = acceleration − gravity in the pitched body frame: at rest on the
  flat (0, 0, +g); on an incline at rest fx = +g·sin(pitch) (the tilt a driver feels).
  Body pitch is taken as the road pitch (no suspension; the car's small yaw misalignment with the
  road is ignored); the road has no banking, so ``road_roll`` is 0.

Events (``PhysicsEvent``): ``lap`` when the car crosses the start/finish line forwards (lap time
interpolated within the frame; ``detail["full_lap"]`` is False for a lap that began at a reset away
from the line), ``crash`` when a wheel leaves the paved road or the body reaches the barrier (the car
stops and stays stopped until ``reset``), and ``reset`` / ``hold`` / ``release`` for the calls of the
same names, delivered with the next step. The lap clock pauses while the car is held or crashed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from drivesim.common.world.track import RoadPosition, Track, study_track
from drivesim.common.world.vehicle import GRAVITY, Vehicle, VehicleControls, VehicleParams

EVENT_KINDS = ("lap", "crash", "reset", "hold", "release")


@dataclass(slots=True)
class PhysicsState:
    """The vehicle and its place on the track at the end of frame ``frame``. SI units, radians.

    Read-only by convention, not frozen: one is built every frame, and a frozen dataclass sets
    each of its 32 fields through ``object.__setattr__`` (7 µs a state against 3 µs).
    """

    frame: int
    sim_time: float
    x: float
    y: float
    z: float  # road height under the car
    heading: float  # counter-clockwise from +x (east), in (-π, π]
    vx: float  # body forward velocity
    vy: float  # body leftward velocity
    ax: float  # body-frame acceleration over the frame
    ay: float
    az: float
    fx: float  # body-frame specific force (acceleration minus gravity)
    fy: float
    fz: float
    yaw_rate: float
    speed: float  # over ground, >= 0
    gear: int  # -1 reverse, 0 neutral, 1..n forward
    gear_selector: str  # "D", "N" or "R" (engaged; a locked-out request is not shown)
    engine_rpm: float
    road_pitch: float  # positive nose-up (incline)
    road_roll: float
    distance: float  # along the centreline, [0, lap length)
    lateral_offset: float  # from the centreline, positive left
    lane: int  # 0..3 from the left lane, -1 off the lanes
    lap: int  # laps completed since the last reset
    lap_time: float  # time in the current lap
    on_road: bool  # car centre inside the paved width
    held: bool
    crashed: bool
    steer_angle: float  # road-wheel angle, positive left
    throttle: float  # applied this frame, 0..1
    brake: float


@dataclass(frozen=True, slots=True)
class PhysicsEvent:
    """Something that happened in a frame: kind is one of EVENT_KINDS."""

    kind: str
    frame: int
    sim_time: float
    lap: int  # laps completed when it happened
    lap_time: float = 0.0  # for "lap": the completed lap's time
    distance: float = 0.0
    detail: dict[str, Any] = field(default_factory=dict)


@dataclass(slots=True)
class StepResult:  # not frozen, as PhysicsState
    state: PhysicsState
    events: list[PhysicsEvent]


def _wrap_angle(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class PhysicsCore:
    """Track + vehicle + lap/crash bookkeeping, stepped one frame at a time."""

    def __init__(
        self,
        track: Track | None = None,
        params: VehicleParams | None = None,
        distance: float = 0.0,
        lane: int = 0,
    ) -> None:
        self.track = track if track is not None else study_track()
        self.vehicle = Vehicle(params)
        self.frame = 0
        self.sim_time = 0.0
        self.held = False
        self.crashed = False
        self._pending: list[PhysicsEvent] = []
        self.lap = 0
        self._road = self.track.project(*self.track.point(0.0, 0.0), 0.0)
        self._unwrapped = 0.0  # distance travelled along the track, not wrapped at the line
        self._next_line = self.track.length  # unwrapped distance of the next start/finish line
        self._lap_start_time = 0.0
        self._lap_from_line = True
        self._vz = 0.0
        self._road_pitch = self._ax = self._ay = self._az = self._fx = self._fz = 0.0
        self._place(distance, lane)
        self._pending.clear()  # the initial placement is not an event

    # ----- control -----

    def reset(self, distance: float = 0.0, lane: int = 0) -> PhysicsState:
        """Put the car at rest on ``lane`` at ``distance``, aligned with the road; clears the crash
        and the lap count. Frame counter and sim time keep running (the clock never goes back)."""
        self._place(distance, lane)
        return self.state

    def hold(self) -> None:
        """Keep the car still at idle whatever the inputs (familiarisation, questionnaires)."""
        if not self.held:
            self.held = True
            self.vehicle.stop()
            self._reset_motion_outputs()
            self._queue("hold")

    def release(self) -> None:
        if self.held:
            self.held = False
            self._queue("release")

    # ----- stepping -----

    def step(self, controls: VehicleControls, dt: float) -> StepResult:
        """Advance one frame of ``dt`` seconds and return the new state and this frame's events."""
        if not (dt > 0.0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a positive finite number, got {dt}")
        self.frame += 1
        self.sim_time += dt
        events = self._pending
        self._pending = []
        vehicle = self.vehicle
        track = self.track

        if self.held or self.crashed:
            vehicle.stop()
            self._lap_start_time += dt  # the lap clock pauses
            self._reset_motion_outputs()
            return StepResult(self._make_state(), events)

        vehicle.step(controls, dt, self._road.grade)
        prev_s = self._road.s
        road = track.project(vehicle.x, vehicle.y, prev_s)
        self._road = road
        delta_s = road.s - prev_s
        half = 0.5 * track.length
        if delta_s > half:
            delta_s -= track.length
        elif delta_s < -half:
            delta_s += track.length
        self._unwrapped += delta_s

        # Vertical motion follows the road: speed along the road times the grade there.
        ch, sh = math.cos(road.heading), math.sin(road.heading)
        c, s = math.cos(vehicle.heading), math.sin(vehicle.heading)
        v_along = (vehicle.vx * c - vehicle.vy * s) * ch + (vehicle.vx * s + vehicle.vy * c) * sh
        vz = v_along * road.grade
        a_up = (vz - self._vz) / dt
        self._vz = vz
        self._set_body_outputs(vehicle.ax, vehicle.ay, a_up, road.grade)

        if self._unwrapped >= self._next_line:
            # Interpolate the crossing time within the frame for an exact lap time.
            frac = (self._unwrapped - self._next_line) / delta_s if delta_s > 0 else 0.0
            t_cross = self.sim_time - dt * min(max(frac, 0.0), 1.0)
            self.lap += 1
            lap_time = t_cross - self._lap_start_time
            events.append(
                PhysicsEvent(
                    "lap",
                    self.frame,
                    self.sim_time,
                    self.lap,
                    lap_time=lap_time,
                    distance=road.s,
                    detail={"full_lap": self._lap_from_line, "crossed_at": t_cross},
                )
            )
            self._lap_start_time = t_cross
            self._lap_from_line = True
            self._next_line += track.length

        reason = self._crash_reason(road)
        if reason:
            speed = vehicle.speed
            self.crashed = True
            vehicle.stop()
            self._reset_motion_outputs()
            events.append(
                PhysicsEvent(
                    "crash",
                    self.frame,
                    self.sim_time,
                    self.lap,
                    lap_time=self.sim_time - self._lap_start_time,
                    distance=road.s,
                    detail={"reason": reason, "speed": speed, "lateral_offset": road.lateral_offset},
                )
            )
        return StepResult(self._make_state(), events)

    @property
    def state(self) -> PhysicsState:
        return self._make_state()

    # ----- internals -----

    def _place(self, distance: float, lane: int) -> None:
        track = self.track
        offset = track.lane_centre_offset(lane)
        centre = track.at(distance)
        x, y = track.point(centre.s, offset)
        self.vehicle.place(x, y, _wrap_angle(centre.heading), self.vehicle.selector)
        self._road = track.project(x, y, centre.s)
        self.crashed = False
        self.lap = 0
        self._lap_start_time = self.sim_time
        self._lap_from_line = min(centre.s, track.length - centre.s) < 1e-6
        self._unwrapped = self._road.s
        # The line lies at multiples of the lap length; a start exactly on it needs a whole lap.
        self._next_line = (math.floor(self._unwrapped / track.length + 1e-9) + 1) * track.length
        self._vz = 0.0
        self._reset_motion_outputs()
        self._queue("reset", detail={"lane": lane})

    def _queue(self, kind: str, detail: dict[str, Any] | None = None) -> None:
        self._pending.append(
            PhysicsEvent(
                kind,
                self.frame,
                self.sim_time,
                self.lap,
                distance=self._road.s,
                detail=detail or {},
            )
        )

    def _reset_motion_outputs(self) -> None:
        self._vz = 0.0
        self._set_body_outputs(0.0, 0.0, 0.0, self._road.grade)

    def _set_body_outputs(self, a_fwd: float, a_left: float, a_up: float, grade: float) -> None:
        pitch = math.atan(grade)
        cp, sp = math.cos(pitch), math.sin(pitch)
        self._road_pitch = pitch
        self._ax = a_fwd * cp + a_up * sp
        self._ay = a_left
        self._az = -a_fwd * sp + a_up * cp
        self._fx = a_fwd * cp + (a_up + GRAVITY) * sp
        self._fz = -a_fwd * sp + (a_up + GRAVITY) * cp

    def _crash_reason(self, road: RoadPosition) -> str:
        track = self.track
        p = self.vehicle.params
        rel = _wrap_angle(self.vehicle.heading - road.heading)
        sr, cr = math.sin(rel), math.cos(rel)
        e = road.lateral_offset
        # Body corners (body centred between the axles) against the barrier lines.
        centre_x = 0.5 * (p.cg_to_front - p.cg_to_rear)
        for bx in (centre_x + 0.5 * p.body_length, centre_x - 0.5 * p.body_length):
            for by in (0.5 * p.body_width, -0.5 * p.body_width):
                corner = e + bx * sr + by * cr
                if corner > track.barrier_left or corner < track.barrier_right:
                    return "barrier"
        # Wheel contact points against the paved edges.
        for wx in (p.cg_to_front, -p.cg_to_rear):
            for wy in (0.5 * p.track_width, -0.5 * p.track_width):
                wheel = e + wx * sr + wy * cr
                if wheel > track.paved_left or wheel < track.paved_right:
                    return "off_road"
        return ""

    def _make_state(self) -> PhysicsState:
        v = self.vehicle
        road = self._road
        return PhysicsState(
            frame=self.frame,
            sim_time=self.sim_time,
            x=v.x,
            y=v.y,
            z=road.z,
            heading=v.heading,
            vx=v.vx,
            vy=v.vy,
            ax=self._ax,
            ay=self._ay,
            az=self._az,
            fx=self._fx,
            fy=self._ay,
            fz=self._fz,
            yaw_rate=v.yaw_rate,
            speed=v.speed,
            gear=v.gear,
            gear_selector=v.selector,
            engine_rpm=v.engine_rpm,
            road_pitch=self._road_pitch,
            road_roll=0.0,
            distance=road.s,
            lateral_offset=road.lateral_offset,
            lane=road.lane,
            lap=self.lap,
            lap_time=self.sim_time - self._lap_start_time,
            on_road=road.on_road,
            held=self.held,
            crashed=self.crashed,
            steer_angle=v.steer_angle,
            throttle=v.throttle,
            brake=v.brake,
        )

"""Driver controls, wheel feedback, vehicle state and physics events."""

from __future__ import annotations

import enum

from drivesim.common.messages.base import JsonValue, Message, doc, message_type


class GearSelector(enum.Enum):
    DRIVE = "D"
    NEUTRAL = "N"
    REVERSE = "R"


@message_type
class Controls(Message):
    """The driver's controls: filtered values drive physics, raw values are kept for the record."""

    steering_wheel_angle: float = doc("steering wheel angle, rad, positive = left (counter-clockwise)")
    throttle: float = doc("throttle after dead zone and low-pass, 0..1")
    brake: float = doc("brake after dead zone and low-pass, 0..1")
    throttle_raw: float = doc("throttle as read from the device, 0..1")
    brake_raw: float = doc("brake as read from the device, 0..1")
    gear_selector: GearSelector = doc("automatic transmission selector: D, N or R")
    buttons: list[str] = doc("names of the mapped buttons held down", default_factory=list)
    device_stamp_ns: int = doc("device event time, ns since the Unix epoch (0 if unknown)", default=0)
    source: str = doc("backend that produced these controls: sdl, evdev, scripted", default="")
    fault: str = doc("'' when the device is healthy; otherwise why controls are neutral", default="")


@message_type
class WheelFeedback(Message):
    """Vibration requested from the wheel's force feedback."""

    frequency_hz: float = doc("vibration frequency, Hz")
    magnitude: float = doc("vibration magnitude, 0..1")


@message_type
class VehicleState(Message):
    """The vehicle at the end of physics frame ``frame``. World frame: x east, y north, z up;
    body frame: x forward, y left, z up. Angles in rad."""

    sim_time: float = doc("simulated time, s")
    x: float = doc("position east, m")
    y: float = doc("position north, m")
    z: float = doc("position up (road height), m")
    heading: float = doc("yaw angle from east, counter-clockwise, rad")
    vx: float = doc("body-frame forward velocity, m/s")
    vy: float = doc("body-frame leftward velocity, m/s")
    ax: float = doc("body-frame forward acceleration from the change of velocity over the frame, m/s²")
    ay: float = doc("body-frame leftward acceleration, m/s²")
    az: float = doc("body-frame upward acceleration, m/s²")
    fx: float = doc("body-frame forward specific force (acceleration minus gravity), m/s²")
    fy: float = doc("body-frame leftward specific force, m/s²")
    fz: float = doc("body-frame upward specific force, m/s²")
    yaw_rate: float = doc("yaw rate, rad/s, positive = turning left")
    speed: float = doc("speed over ground, m/s")
    gear: int = doc("engaged gear: -1 reverse, 0 neutral, 1.. forward")
    gear_selector: GearSelector = doc("selector position")
    engine_rpm: float = doc("engine speed, rpm")
    road_pitch: float = doc("road pitch under the car, rad, positive = nose up (incline)")
    road_roll: float = doc("road bank under the car, rad")
    distance: float = doc("distance along the track centreline, m")
    lateral_offset: float = doc("offset from the centreline, m, positive = left")
    lane: int = doc("lane index from the left, 0..3; -1 off the lanes")
    lap: int = doc("laps completed")
    lap_time: float = doc("time in the current lap, s")
    on_road: bool = doc("inside the paved road")
    held: bool = doc("car held still at idle (familiarisation, after reset)")
    crashed: bool = doc("car stopped by a crash until reset")
    steer_angle: float = doc("road-wheel steering angle, rad")
    throttle: float = doc("throttle applied this frame, 0..1")
    brake: float = doc("brake applied this frame, 0..1")
    frame_late_ns: int = doc("how late this frame started against its deadline, ns", default=0)
    frame_start_ns: int = doc("wall clock when physics started this frame, ns since the Unix epoch (0: unknown)",
                              default=0)  # fmt: skip


class PhysicsEventKind(enum.Enum):
    LAP = "lap"
    CRASH = "crash"
    RESET = "reset"
    HOLD = "hold"
    RELEASE = "release"


@message_type
class PhysicsEvent(Message):
    """Something that happened in the simulation: a lap completed, a crash, a reset, hold or release."""

    kind: PhysicsEventKind = doc("lap, crash, reset, hold or release")
    sim_time: float = doc("simulated time of the event, s")
    lap: int = doc("laps completed when the event happened")
    lap_time: float = doc("for 'lap': the completed lap's time, s", default=0.0)
    distance: float = doc("distance along the track, m", default=0.0)
    detail: dict[str, JsonValue] = doc("event-specific details, e.g. crash cause", default_factory=dict)

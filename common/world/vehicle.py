"""Vehicle model: single-track dynamics with a Magic-Formula lateral tyre, blended into a kinematic
single-track model at walking speed, plus an automatic-transmission drivetrain.

Conventions: world x east, y north, heading counter-clockwise from east; body x forward, y left.
Road grade is dz/ds (positive uphill); its pitch angle is atan(grade).

Model (after the vehicle-dynamics reference):

* Lateral/yaw: dynamic single track (states vx, vy, r). Axle lateral forces from a simplified
  Magic Formula F_y = D·sin(C·atan(Bα − E(Bα − atan Bα))), D = μ·F_z reduced by the longitudinal
  force on the axle (friction ellipse); axle loads include longitudinal load transfer.
* Low speed: the slip angles divide by vx, so below ``blend_speed_high`` the derivatives of vy and r
  are blended (smoothstep weight) with a kinematic single track that relaxes vy and r towards
  their rolling-without-slip values (r = vx·tan δ / l, vy = r·l_r). The weight is C¹ in speed, so
  nothing steps across the switch and nothing divides by zero at standstill. Reversing is always
  kinematic (speed is capped at ``reverse_speed_max``).
* Longitudinal: m_eq·v̇ = F_drive − F_aero − m·g·sin θ − (F_roll + F_brake)·sgn(v), where rolling
  resistance and brakes act as Coulomb friction: when they can hold the car, it stays exactly at
  v = 0 (no chatter about zero, no creeping backwards from the brakes).
* Drivetrain: engine torque curve × torque-converter multiplication × gear × final drive; shift
  schedule in engine rpm, interpolated by throttle, with hysteresis checked at load time; each shift
  hands the torque over from the old ratio to the new one along a raised cosine over ``shift_time``
  (a clutch-to-clutch shift's torque phase), so the drive force never steps; idle creep in D and R,
  fading with speed as a torque converter's does (F_c0·(1 − v/v_c)) or, with ``creep_mode =
  "constant"``, the paper's "constant idle acceleration" (F_c0 at any speed); traction limited by
  μ·F_z on the driven axle.

Integration is semi-implicit Euler with substeps no longer than ``max_substep`` (the tyre
equations are stiff at low speed), so a 90 Hz frame and a 1000 Hz frame give the same dynamics.
"""

from __future__ import annotations

import bisect
import dataclasses
import functools
import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

GRAVITY = 9.81
RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)
SELECTORS = ("D", "N", "R")
CREEP_MODES = ("fading", "constant")


class VehicleConfigError(ValueError):
    """A vehicle parameter is missing, of the wrong type or out of range."""


def _default_torque_curve() -> list[tuple[float, float]]:
    # 2.0 l petrol engine, ≈135 kW at 5500 rpm (mid-size sedan band 110–150 kW).
    return [
        (750.0, 130.0),
        (1500.0, 190.0),
        (2000.0, 230.0),
        (4500.0, 240.0),
        (5500.0, 235.0),
        (6200.0, 205.0),
        (6500.0, 190.0),
    ]


@dataclass(frozen=True)
class VehicleParams:
    """Vehicle parameters, SI units. Defaults: a front-wheel-drive mid-size sedan with driver."""

    mass: float = 1550.0  # kg, incl. driver
    yaw_inertia: float = 2700.0  # kg·m²
    cg_to_front: float = 1.12  # m, CG to front axle (59 % of the load on the front axle)
    cg_to_rear: float = 1.63  # m
    cg_height: float = 0.55  # m
    track_width: float = 1.58  # m, between wheel centres
    body_length: float = 4.85  # m
    body_width: float = 1.85  # m
    wheel_radius: float = 0.32  # m, rolling radius
    drag_coefficient: float = 0.29
    frontal_area: float = 2.25  # m²
    air_density: float = 1.225  # kg/m³
    rolling_resistance: float = 0.013
    rolling_resistance_v2: float = 6.5e-6  # s²/m², speed-dependent part
    tyre_mu: float = 1.0
    tyre_b_front: float = 10.0  # Magic Formula stiffness factor, dry tarmac
    tyre_b_rear: float = 12.0  # stiffer rear: mild understeer, stable at the limit
    tyre_c: float = 1.9
    tyre_e: float = 0.97
    steering_ratio: float = 15.7
    steering_wheel_max_deg: float = 450.0
    idle_rpm: float = 750.0
    max_rpm: float = 6500.0
    torque_curve: list[tuple[float, float]] = field(default_factory=_default_torque_curve)  # (rpm, N·m)
    gear_ratios: list[float] = field(default_factory=lambda: [4.148, 2.370, 1.556, 1.155, 0.859, 0.686])
    reverse_ratio: float = 3.394
    final_drive: float = 3.3
    drivetrain_efficiency: float = 0.9
    converter_stall_rpm: float = 2400.0  # engine speed at full throttle with the wheels stopped
    converter_stall_torque_ratio: float = 2.0
    converter_coupling_ratio: float = 0.85  # turbine/engine speed ratio above which there is no gain
    rotating_mass_factor: float = 0.04  # equivalent mass = m·(1 + this + 0.0025·gear_ratio²)
    upshift_rpm_light: float = 2000.0  # shift schedule at zero throttle ...
    upshift_rpm_full: float = 6000.0  # ... and at full throttle (interpolated)
    downshift_rpm_light: float = 1000.0
    downshift_rpm_full: float = 3200.0
    shift_time: float = 0.4  # s, torque handover from the old gear's ratio to the new one
    min_time_in_gear: float = 0.6  # s, no new shift before this
    creep_force: float = 900.0  # N at standstill in D or R, no throttle
    creep_speed: float = 2.5  # m/s at which the creep force has faded to zero ("fading")
    # "fading": a torque converter's creep, gone above creep_speed. "constant": the paper's Fig. 2,
    # "a constant idle acceleration" added in Drive, at every speed (the car then rolls on to the
    # speed where drag and rolling resistance eat creep_force: ≈ 40 m/s for the defaults).
    creep_mode: str = "fading"
    max_brake_decel: float = 9.5  # m/s² at full pedal (capped by the tyres)
    brake_front_share: float = 0.65
    reverse_speed_max: float = 6.0  # m/s
    selector_change_speed: float = 0.5  # m/s, D↔R only below this (shift lock)
    blend_speed_low: float = 1.0  # m/s: fully kinematic below ...
    blend_speed_high: float = 3.0  # ... fully dynamic above
    kinematic_time_constant: float = 0.03  # s, relaxation of vy and r in the kinematic model
    max_substep: float = 0.002  # s

    # Cached (the parameters are frozen): the lane follower reads both every frame.
    @functools.cached_property
    def wheelbase(self) -> float:
        return self.cg_to_front + self.cg_to_rear

    @functools.cached_property
    def max_road_wheel_angle(self) -> float:
        return math.radians(self.steering_wheel_max_deg) / self.steering_ratio

    def __post_init__(self) -> None:
        positive = [
            "mass",
            "yaw_inertia",
            "cg_to_front",
            "cg_to_rear",
            "cg_height",
            "track_width",
            "body_length",
            "body_width",
            "wheel_radius",
            "drag_coefficient",
            "frontal_area",
            "air_density",
            "tyre_mu",
            "tyre_b_front",
            "tyre_b_rear",
            "tyre_c",
            "steering_ratio",
            "steering_wheel_max_deg",
            "idle_rpm",
            "max_rpm",
            "reverse_ratio",
            "final_drive",
            "drivetrain_efficiency",
            "converter_stall_rpm",
            "converter_stall_torque_ratio",
            "converter_coupling_ratio",
            "shift_time",
            "creep_speed",
            "max_brake_decel",
            "reverse_speed_max",
            "selector_change_speed",
            "blend_speed_low",
            "blend_speed_high",
            "kinematic_time_constant",
            "max_substep",
            "upshift_rpm_light",
            "upshift_rpm_full",
            "downshift_rpm_light",
            "downshift_rpm_full",
        ]
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise VehicleConfigError(f"vehicle.{name} must be a finite number, got {value!r}")
            if value <= 0:
                raise VehicleConfigError(f"vehicle.{name} must be > 0, got {value}")
        for name in ("rolling_resistance", "rolling_resistance_v2", "rotating_mass_factor", "creep_force"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
                raise VehicleConfigError(f"vehicle.{name} must be a finite number >= 0, got {value!r}")
        if not 0 < self.drivetrain_efficiency <= 1:
            raise VehicleConfigError("vehicle.drivetrain_efficiency must be in (0, 1]")
        if not 0 <= self.brake_front_share <= 1:
            raise VehicleConfigError("vehicle.brake_front_share must be in [0, 1]")
        if not -1 < self.tyre_e <= 1:
            raise VehicleConfigError("vehicle.tyre_e must be in (-1, 1]")
        if self.creep_mode not in CREEP_MODES:
            raise VehicleConfigError(f"vehicle.creep_mode must be one of {CREEP_MODES}, got {self.creep_mode!r}")
        if self.max_substep > 0.01:
            raise VehicleConfigError("vehicle.max_substep must be <= 0.01 s (stiff tyre dynamics)")
        if self.blend_speed_high <= self.blend_speed_low:
            raise VehicleConfigError("vehicle.blend_speed_high must exceed blend_speed_low")
        if self.idle_rpm >= self.converter_stall_rpm or self.converter_stall_rpm >= self.max_rpm:
            raise VehicleConfigError("vehicle: need idle_rpm < converter_stall_rpm < max_rpm")
        curve = self.torque_curve
        if len(curve) < 2 or any(len(p) != 2 for p in curve):
            raise VehicleConfigError("vehicle.torque_curve must be a list of at least two [rpm, N·m] pairs")
        rpms = [float(p[0]) for p in curve]
        if any(b <= a for a, b in itertools.pairwise(rpms)) or any(float(p[1]) < 0 for p in curve):
            raise VehicleConfigError("vehicle.torque_curve rpm must increase and torque must be >= 0")
        if not self.gear_ratios or any(r <= 0 for r in self.gear_ratios):
            raise VehicleConfigError("vehicle.gear_ratios must be a non-empty list of positive ratios")
        if any(b >= a for a, b in zip(self.gear_ratios, self.gear_ratios[1:], strict=False)):
            raise VehicleConfigError("vehicle.gear_ratios must decrease from first to top gear")
        # Hysteresis: right after an upshift the engine must sit above the downshift point, at
        # every throttle, or the gearbox would hunt.
        for throttle in (0.0, 1.0):
            up = self.upshift_rpm(throttle)
            down = self.downshift_rpm(throttle)
            if up > self.max_rpm:
                raise VehicleConfigError("vehicle: upshift rpm exceeds max_rpm")
            for n in range(len(self.gear_ratios) - 1):
                after = up * self.gear_ratios[n + 1] / self.gear_ratios[n]
                if down >= 0.95 * after:
                    raise VehicleConfigError(
                        f"vehicle shift schedule has no hysteresis at throttle {throttle}: upshift "
                        f"{n + 1}→{n + 2} at {up:.0f} rpm lands at {after:.0f} rpm, not above the "
                        f"downshift point {down:.0f} rpm (+5 %)"
                    )

    def upshift_rpm(self, throttle: float) -> float:
        return self.upshift_rpm_light + throttle * (self.upshift_rpm_full - self.upshift_rpm_light)

    def downshift_rpm(self, throttle: float) -> float:
        return self.downshift_rpm_light + throttle * (self.downshift_rpm_full - self.downshift_rpm_light)

    @classmethod
    def from_dict(cls, config: Mapping[str, Any]) -> VehicleParams:
        """Build from a config table; unknown keys and wrong types are errors that name the key."""
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(config) - set(known))
        if unknown:
            raise VehicleConfigError(f"unknown vehicle parameter(s): {', '.join(unknown)}")
        values: dict[str, Any] = {}
        for key, value in config.items():
            if key == "torque_curve":
                try:
                    values[key] = [(float(rpm), float(nm)) for rpm, nm in value]
                except (TypeError, ValueError) as exc:
                    raise VehicleConfigError("vehicle.torque_curve must be [[rpm, N·m], ...]") from exc
            elif key == "gear_ratios":
                if not isinstance(value, list | tuple) or not all(
                    isinstance(v, int | float) and not isinstance(v, bool) for v in value
                ):
                    raise VehicleConfigError("vehicle.gear_ratios must be a list of numbers")
                values[key] = [float(v) for v in value]
            elif key == "creep_mode":
                values[key] = value  # checked in __post_init__
            else:
                if isinstance(value, bool) or not isinstance(value, int | float):
                    raise VehicleConfigError(f"vehicle.{key} must be a number, got {value!r}")
                values[key] = float(value)
        return cls(**values)


@dataclass(slots=True)
class VehicleControls:
    """Driver inputs for one step. Read-only by convention, not frozen: two are built a frame
    (the lane follower's, the physics service's), and a frozen dataclass's construction costs 3x."""

    steering_wheel_angle: float = 0.0  # rad, positive = left (counter-clockwise), ±450° usable
    throttle: float = 0.0  # 0..1
    brake: float = 0.0  # 0..1
    gear_selector: str = "D"  # "D", "N" or "R"


def _finite_clamped(value: float, lo: float, hi: float) -> float:
    # Non-finite driver input is treated as released (0): a glitching device must not poison the state.
    if not math.isfinite(value):
        return 0.0
    return lo if value < lo else hi if value > hi else value


class Vehicle:
    """Mutable vehicle state plus the integrator. Plain floats throughout (fast per step)."""

    def __init__(self, params: VehicleParams | None = None) -> None:
        self.params = params or VehicleParams()
        p = self.params
        self._curve_rpm = [float(r) for r, _ in p.torque_curve]
        self._curve_nm = [float(t) for _, t in p.torque_curve]
        self._drag_k = 0.5 * p.air_density * p.drag_coefficient * p.frontal_area
        self.place(0.0, 0.0, 0.0)

    # ----- state management -----

    def place(self, x: float, y: float, heading: float, selector: str = "D") -> None:
        """Put the car at rest at a pose (reset)."""
        self.x = x
        self.y = y
        self.heading = heading
        self.vx = 0.0
        self.vy = 0.0
        self.yaw_rate = 0.0
        self.selector = selector if selector in SELECTORS else "D"
        self.gear = {"D": 1, "N": 0, "R": -1}[self.selector]
        self.engine_rpm = self.params.idle_rpm
        self.steer_angle = 0.0
        self.throttle = 0.0
        self.brake = 0.0
        self.ax = 0.0  # frame acceleration, yaw-aligned horizontal frame (see step)
        self.ay = 0.0
        self._long_accel = 0.0  # last substep's longitudinal acceleration, for load transfer
        self._shift_timer = 0.0
        self._shift_from = 0.0  # the ratio a shift in progress started from
        self._time_in_gear = 0.0

    def stop(self) -> None:
        """Zero all motion (crash, hold); the pose stays."""
        self.vx = self.vy = self.yaw_rate = 0.0
        self.ax = self.ay = 0.0
        self._long_accel = 0.0
        self.engine_rpm = self.params.idle_rpm
        self.throttle = self.brake = 0.0

    @property
    def speed(self) -> float:
        return math.hypot(self.vx, self.vy)

    # ----- stepping -----

    def step(self, controls: VehicleControls, dt: float, grade: float = 0.0) -> None:
        """Advance by ``dt`` seconds (split into substeps) on a road of the given grade."""
        if not (dt > 0.0 and math.isfinite(dt)) or dt > 1.0:
            raise ValueError(f"dt must be in (0, 1] s, got {dt}")
        p = self.params
        grade = _finite_clamped(grade, -0.5, 0.5)
        max_delta = p.max_road_wheel_angle * p.steering_ratio
        wheel = _finite_clamped(controls.steering_wheel_angle, -max_delta, max_delta)
        self.steer_angle = wheel / p.steering_ratio
        self.throttle = _finite_clamped(controls.throttle, 0.0, 1.0)
        self.brake = _finite_clamped(controls.brake, 0.0, 1.0)
        self._select(controls.gear_selector)

        c0, s0 = math.cos(self.heading), math.sin(self.heading)
        vwx0 = self.vx * c0 - self.vy * s0
        vwy0 = self.vx * s0 + self.vy * c0
        heading0 = self.heading
        n = max(1, math.ceil(dt / p.max_substep - 1e-9))
        h = dt / n
        self._integrate(n, h, grade)
        # Frame acceleration from the change of world velocity over the frame, expressed in the
        # mid-frame yaw axes: contains the centripetal term, so steady cornering gives v²/R.
        c1, s1 = math.cos(self.heading), math.sin(self.heading)
        awx = (self.vx * c1 - self.vy * s1 - vwx0) / dt
        awy = (self.vx * s1 + self.vy * c1 - vwy0) / dt
        turned = (self.heading - heading0 + math.pi) % (2.0 * math.pi) - math.pi
        mid = heading0 + 0.5 * turned
        cm, sm = math.cos(mid), math.sin(mid)
        self.ax = awx * cm + awy * sm
        self.ay = -awx * sm + awy * cm

    def _select(self, requested: str) -> None:
        p = self.params
        if requested not in SELECTORS or requested == self.selector:
            return
        # Shift lock: entering D or R against the direction of travel only near standstill.
        moving_against = (requested == "D" and self.vx < -p.selector_change_speed) or (
            requested == "R" and self.vx > p.selector_change_speed
        )
        if moving_against:
            return
        self.selector = requested
        self._time_in_gear = 0.0
        self._shift_timer = 0.0
        if requested == "N":
            self.gear = 0
        elif requested == "R":
            self.gear = -1
        else:
            self.gear = self._gear_for_speed(self.throttle)

    def _start_shift(self, gear: int) -> None:
        self._shift_from = self._effective_ratio()
        self.gear = gear
        self._shift_timer = self.params.shift_time
        self._time_in_gear = 0.0

    def _effective_ratio(self) -> float:
        """The gearbox ratio now. A shift hands the torque over from the old ratio to the new one
        along a raised cosine over ``shift_time`` (the off-going clutch releasing while the
        on-coming one applies): the drive force, the engine speed and the rotating mass change
        smoothly, with zero slope at both ends, instead of stepping — a step in the drive force is a
        step in a_x, which the study's unfiltered pitch cue would pass to the seat as a jolt."""
        p = self.params
        if self.gear <= 0:
            return p.reverse_ratio
        ratio = p.gear_ratios[self.gear - 1]
        if self._shift_timer > 0.0 and self._shift_from > 0.0:
            w = 0.5 * (1.0 - math.cos(math.pi * (1.0 - self._shift_timer / p.shift_time)))
            return self._shift_from + w * (ratio - self._shift_from)
        return ratio

    def _gear_for_speed(self, throttle: float) -> int:
        p = self.params
        wheel_rpm = max(self.vx, 0.0) / p.wheel_radius * RPM_PER_RAD_S
        for g, ratio in enumerate(p.gear_ratios, start=1):
            if wheel_rpm * ratio * p.final_drive < p.upshift_rpm(throttle):
                return g
        return len(p.gear_ratios)

    def _integrate(self, n: int, h: float, grade: float) -> None:
        """``n`` substeps of ``h`` seconds: semi-implicit Euler of the single track and the drivetrain.

        The hot loop of the simulator (six substeps per 90 Hz frame), so it is written for
        CPython: the parameters and the state are locals for the whole frame, what cannot change
        within a frame (grade, steering, pedals) is computed once, and the drivetrain, tyre and
        blend functions are written out in the loop instead of called. ``max``/``min`` of two
        floats are written as the conditionals they are (``max(a, b)`` is ``b if b > a else a``,
        also for ties and NaN), and every expression keeps the order of its operations, so the
        states are bit for bit what the step-by-step model gave (tests/replay holds them).
        """
        p = self.params
        m = p.mass
        lf, lr = p.cg_to_front, p.cg_to_rear
        wb = lf + lr
        cg_height = p.cg_height
        wheel_radius = p.wheel_radius
        final_drive = p.final_drive
        ratios = p.gear_ratios
        top_gear = len(ratios)
        reverse_ratio = p.reverse_ratio
        idle_rpm, max_rpm = p.idle_rpm, p.max_rpm
        neutral_span = p.max_rpm - 0.05 * p.max_rpm - p.idle_rpm
        stall_span = p.converter_stall_rpm - idle_rpm
        gain_span = p.converter_stall_torque_ratio - 1.0
        coupling = p.converter_coupling_ratio
        efficiency = p.drivetrain_efficiency
        up_light, up_span = p.upshift_rpm_light, p.upshift_rpm_full - p.upshift_rpm_light
        down_light, down_span = p.downshift_rpm_light, p.downshift_rpm_full - p.downshift_rpm_light
        min_time_in_gear = p.min_time_in_gear
        shift_time = p.shift_time
        reverse_speed_max = p.reverse_speed_max
        constant_creep = p.creep_mode == "constant"
        creep_force, creep_speed = p.creep_force, p.creep_speed
        curve_rpm, curve_nm = self._curve_rpm, self._curve_nm
        rpm_lo, rpm_hi = curve_rpm[0], curve_rpm[-1]
        mu = p.tyre_mu
        b_front, b_rear, tyre_c, tyre_e = p.tyre_b_front, p.tyre_b_rear, p.tyre_c, p.tyre_e
        rr, rr_v2 = p.rolling_resistance, p.rolling_resistance_v2
        drag_k = self._drag_k
        mass_factor = 1.0 + p.rotating_mass_factor
        blend_low, blend_span = p.blend_speed_low, p.blend_speed_high - p.blend_speed_low
        iz = p.yaw_inertia
        tau = p.kinematic_time_constant
        rear_brake_share = 1.0 - p.brake_front_share
        cos, sin, atan, atan2, sqrt, copysign = math.cos, math.sin, math.atan, math.atan2, math.sqrt, math.copysign
        isfinite = math.isfinite
        two_pi = 2.0 * math.pi

        # Constant over the frame: the road's grade, the steering and the pedals.
        cos_t = 1.0 / math.sqrt(1.0 + grade * grade)
        sin_t = grade * cos_t
        m_g = m * GRAVITY
        weight_n = m_g * cos_t
        min_axle_load = 0.1 * weight_n
        slope_force = m_g * sin_t
        delta = self.steer_angle
        cos_d, sin_d, tan_d = math.cos(delta), math.sin(delta), math.tan(delta)
        thr = self.throttle
        brake_force = self.brake * m * p.max_brake_decel
        brake_cap = mu * weight_n
        if brake_cap < brake_force:
            brake_force = brake_cap
        front_brake = p.brake_front_share * brake_force
        rear_brake = rear_brake_share * brake_force
        free_rpm = idle_rpm + thr * stall_span
        up_rpm = up_light + thr * up_span
        down_rpm = down_light + thr * down_span

        vx, vy, r = self.vx, self.vy, self.yaw_rate
        x, y, heading = self.x, self.y, self.heading
        gear = self.gear
        engine_rpm = self.engine_rpm
        long_accel = self._long_accel
        shift_timer, shift_from, time_in_gear = self._shift_timer, self._shift_from, self._time_in_gear

        for _ in range(n):
            # Axle loads with longitudinal load transfer (last substep's acceleration).
            fz_front = (weight_n * lr - m * long_accel * cg_height) / wb
            if not fz_front > min_axle_load:
                fz_front = min_axle_load
            fz_rear = weight_n - fz_front
            if not fz_rear > min_axle_load:
                fz_rear = min_axle_load

            # The drive force along body x (before the traction limit); gear and rpm on the way.
            if gear == 0:
                engine_rpm = idle_rpm + thr * neutral_span
                drive = 0.0
            else:
                direction = 1.0 if gear > 0 else -1.0
                time_in_gear += h
                if gear > 0:
                    wheel_rpm = (0.0 if vx < 0.0 else vx) / wheel_radius * RPM_PER_RAD_S
                    in_gear = wheel_rpm * ratios[gear - 1] * final_drive
                    if shift_timer <= 0.0 and time_in_gear >= min_time_in_gear:
                        shift_to = 0
                        if gear < top_gear and in_gear > up_rpm:
                            shift_to = gear + 1
                        elif gear > 1 and in_gear < down_rpm:
                            shift_to = gear - 1
                        if shift_to:
                            # From the ratio in effect now: no shift is in progress, so the gear's.
                            shift_from = ratios[gear - 1]
                            gear = shift_to
                            shift_timer = shift_time
                            time_in_gear = 0.0
                if gear <= 0:
                    eff_ratio = reverse_ratio
                else:
                    eff_ratio = ratios[gear - 1]
                    if shift_timer > 0.0 and shift_from > 0.0:
                        w_shift = 0.5 * (1.0 - cos(math.pi * (1.0 - shift_timer / shift_time)))
                        eff_ratio = shift_from + w_shift * (eff_ratio - shift_from)
                ratio = eff_ratio * final_drive
                turbine_rpm = abs(vx) / wheel_radius * RPM_PER_RAD_S * ratio
                engine_rpm = free_rpm if free_rpm > turbine_rpm else turbine_rpm
                speed_ratio = turbine_rpm / engine_rpm
                slip = 1.0 - speed_ratio / coupling
                gain = 1.0 + gain_span * (slip if slip > 0.0 else 0.0)
                # Engine torque from the curve, faded to zero over the last 300 rpm (rev limiter).
                if engine_rpm <= rpm_lo:
                    torque = curve_nm[0]
                elif engine_rpm >= rpm_hi:
                    torque = curve_nm[-1]
                else:
                    j = bisect.bisect_right(curve_rpm, engine_rpm) - 1
                    t = (engine_rpm - curve_rpm[j]) / (curve_rpm[j + 1] - curve_rpm[j])
                    torque = curve_nm[j] + t * (curve_nm[j + 1] - curve_nm[j])
                fade = (max_rpm - engine_rpm) / 300.0
                torque = torque * (0.0 if fade <= 0 else 1.0 if fade >= 1 else fade)
                engine_force = thr * torque * gain * ratio * efficiency / wheel_radius
                if shift_timer > 0.0:
                    shift_timer -= h
                    shift_timer = shift_timer if shift_timer > 0.0 else 0.0
                if direction < 0:
                    engine_force *= _finite_clamped(reverse_speed_max + vx, 0.0, 1.0)
                if constant_creep:
                    creep = creep_force
                else:
                    # _finite_clamped(·, 0.0, 1.5) written out.
                    fade_in = 1.0 - direction * vx / creep_speed
                    if not isfinite(fade_in):
                        fade_in = 0.0
                    fade_in = 0.0 if fade_in < 0.0 else 1.5 if fade_in > 1.5 else fade_in
                    creep = creep_force * fade_in
                drive = direction * (engine_force + creep)

            drive_limit = mu * fz_front  # front-wheel drive
            drive = drive if drive < drive_limit else drive_limit
            drive = drive if drive > -drive_limit else -drive_limit
            roll_force = (rr + rr_v2 * vx * vx) * weight_n
            aero = drag_k * vx * abs(vx)
            if gear <= 0:
                gear_ratio = reverse_ratio
            else:
                gear_ratio = ratios[gear - 1]
                if shift_timer > 0.0 and shift_from > 0.0:
                    w_shift = 0.5 * (1.0 - cos(math.pi * (1.0 - shift_timer / shift_time)))
                    gear_ratio = shift_from + w_shift * (gear_ratio - shift_from)
            m_eq = m * (mass_factor + 0.0025 * gear_ratio * gear_ratio)

            # Dynamic single track, weighted in only above walking speed (smoothstep in speed).
            w = (vx - blend_low) / blend_span
            w = 0.0 if w <= 0.0 else 1.0 if w >= 1.0 else w * w * (3.0 - 2.0 * w)
            if w > 0.0:
                vx_eff = 0.5 if vx < 0.5 else vx
                alpha_f = atan2(vy + lf * r, vx_eff) - delta
                alpha_r = atan2(vy - lr * r, vx_eff)
                fx_front = abs(drive)
                if front_brake > fx_front:
                    fx_front = front_brake
                # Magic Formula per axle; the friction ellipse leaves at least 10 % for cornering.
                peak = mu * fz_front
                d = peak * peak - fx_front * fx_front
                floor = 0.01 * peak * peak
                ba = b_front * alpha_f
                fy_front = -(sqrt(floor if floor > d else d) * sin(tyre_c * atan(ba - tyre_e * (ba - atan(ba)))))
                peak = mu * fz_rear
                d = peak * peak - rear_brake * rear_brake
                floor = 0.01 * peak * peak
                ba = b_rear * alpha_r
                fy_rear = -(sqrt(floor if floor > d else d) * sin(tyre_c * atan(ba - tyre_e * (ba - atan(ba)))))
                vy_dot_dyn = (fy_front * cos_d + fy_rear) / m - r * vx
                r_dot_dyn = (lf * fy_front * cos_d - lr * fy_rear) / iz
                long_coupling = w * (m_eq * r * vy - fy_front * sin_d)
            else:
                vy_dot_dyn = r_dot_dyn = long_coupling = 0.0
            r_kin = vx * tan_d / wb
            vy_kin = r_kin * lr
            vy_dot = w * vy_dot_dyn + (1.0 - w) * (vy_kin - vy) / tau
            r_dot = w * r_dot_dyn + (1.0 - w) * (r_kin - r) / tau

            # Longitudinal with Coulomb friction (rolling resistance + brakes) so a stopped car stays put.
            active = drive - aero - slope_force + long_coupling
            friction = roll_force + brake_force
            if vx == 0.0:
                vx_new = 0.0 if abs(active) <= friction else h * (active - copysign(friction, active)) / m_eq
            else:
                vx_new = vx + h * (active - copysign(friction, vx)) / m_eq
                if (vx_new > 0.0) != (vx > 0.0) and abs(active) <= friction:
                    vx_new = 0.0  # came to rest within the substep
            long_accel = (vx_new - vx) / h - r * vy

            vy_new = vy + h * vy_dot
            r_new = r + h * r_dot
            if vx_new == 0.0 and w == 0.0:
                # At rest the kinematic targets are zero; snap tiny residues so a parked car is exactly still.
                if abs(vy_new) < 1e-9:
                    vy_new = 0.0
                if abs(r_new) < 1e-9:
                    r_new = 0.0
            vx, vy, r = vx_new, vy_new, r_new
            heading = heading + h * r_new
            c, s = cos(heading), sin(heading)
            x += h * (vx_new * c - vy_new * s)
            y += h * (vx_new * s + vy_new * c)
            # Keep heading bounded for long runs without changing its meaning.
            if heading > math.pi:
                heading -= two_pi
            elif heading < -math.pi:
                heading += two_pi

        self.vx, self.vy, self.yaw_rate = vx, vy, r
        self.x, self.y, self.heading = x, y, heading
        self.gear = gear
        self.engine_rpm = engine_rpm
        self._long_accel = long_accel
        self._shift_timer, self._shift_from, self._time_in_gear = shift_timer, shift_from, time_in_gear

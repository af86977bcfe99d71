"""The input service: the driver's controls for physics, and the wheel's vibration.

Backends (param ``backend``): ``scripted`` (an autopilot following a lane, the embedded
default), ``sdl`` (any wheel or game controller through SDL2) or ``evdev`` (a Linux input node
read directly). A device's raw values go through the mapping profile (axes, inverted or
combined pedals, D/N/R buttons, dead zones), then throttle and brake through a first-order
low-pass (``throttle_tau_s``, ``brake_tau_s``; 0 = off). Controls carry both raw and filtered
values and the device's event time.

Publishing: on every ``vehicle_state`` (once per physics frame) and on its own timer at
``rate_hz`` (≥ 100 Hz), so controls flow when physics is absent too; latest value wins.

Vibration: frequency and magnitude from the car's speed (piecewise-linear tables), sent to
the wheel's force feedback and published on ``wheel_feedback`` at ``vibration_rate_hz``.

Faults: a device that goes away gives neutral controls (no throttle, full brake, steering
centred) with ``fault`` saying why, and is reopened every ``reconnect_interval_s``; the
scripted driver does the same when it stops seeing vehicle states.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass
from typing import Any, Protocol

from drivesim.common.clock import RateKeeper
from drivesim.common.config import ConfigError, Params, param
from drivesim.common.messages import Controls, GearSelector, Message, VehicleState, WheelFeedback
from drivesim.common.runtime import Core, Inbox, Input, Output
from drivesim.common.world.track import track_for
from drivesim.common.world.vehicle import VehicleParams
from drivesim.services.input.processing import DeviceReading, LowPass, Mapper, VibrationCurve
from drivesim.services.input.profile import MappingProfile, ProfileError, load_profile
from drivesim.services.input.scripted import DriverStyle, ScriptedDriver

_GEAR = {"D": GearSelector.DRIVE, "N": GearSelector.NEUTRAL, "R": GearSelector.REVERSE}
PHYSICS_LIVE_NS = 50_000_000  # frames this recent mean physics is running (≥ 20 Hz)
# What a car on the track can physically be: a state beyond these is valid on the wire but not a
# car (1e308 m/s made the driver's curve preview infinite). Fields past them are clamped, counted
# ('states_clamped') and named in last_error; the driver and the vibration never see them.
MAX_SPEED = 150.0  # m/s (the cueing's bound too)
MAX_POSITION = 1e6  # m from the origin: the track is a few km across


class DeviceBackend(Protocol):
    name: str
    ff_mode: str

    def open(self, now_ns: int) -> None: ...
    def poll(self, now_ns: int) -> DeviceReading: ...
    def vibrate(self, frequency_hz: float, magnitude: float, now_ns: int) -> None: ...
    def set_rumble_band(self, band_hz: tuple[float, float]) -> None: ...
    def close(self) -> None: ...
    def detail(self) -> dict[str, Any]: ...


@dataclass
class InputParams(Params):
    backend: str = param("scripted", "where controls come from", choices=("scripted", "sdl", "evdev"), live=False)
    profile: str = param("g920", "mapping profile: a shipped name (g920, gamepad, ...) or a TOML file", live=False)
    device: str = param(
        "", "sdl: joystick index or name part; evdev: /dev/input/eventN; empty = first the profile matches", live=False
    )
    rate_hz: float = param(120.0, "own publish rate, for when no vehicle_state arrives", unit="Hz", min=100, max=1000)
    throttle_tau_s: float = param(0.3, "throttle low-pass time constant, 0 = off", unit="s", min=0.0, max=10.0)
    brake_tau_s: float = param(0.3, "brake low-pass time constant, 0 = off", unit="s", min=0.0, max=10.0)
    reconnect_interval_s: float = param(
        1.0, "how often to look for a device that went away", unit="s", min=0.05, max=30.0, live=False
    )
    vibration: bool = param(True, "vibrate the wheel with speed (the study's speed cue)")
    vibration_rate_hz: float = param(
        30.0, "how often the vibration is updated and published", unit="Hz", min=1, max=200
    )
    vibration_speeds: list[float] = param([0.0, 5.0, 15.0, 25.0, 35.0], "speeds of the vibration tables", unit="m/s")
    vibration_frequencies_hz: list[float] = param(
        [0.0, 10.0, 20.0, 30.0, 40.0], "vibration frequency at each of vibration_speeds", unit="Hz"
    )
    vibration_magnitudes: list[float] = param(
        [0.0, 0.05, 0.15, 0.25, 0.35], "vibration magnitude (0..1) at each of vibration_speeds"
    )
    rumble_hold_s: float = param(
        0.25, "each rumble request lasts this long, so a dead service stops the motors", unit="s", min=0.05, max=5.0
    )
    track: str = param("", "scripted: track file (TOML); empty = the study's highway", live=False)
    script_lane: int = param(0, "scripted: lane to follow, 0 = left lane", min=0, max=3)
    script_speed_at_distance: list[float] = param([0.0], "scripted: distances of the speed profile", unit="m")
    script_speeds: list[float] = param([25.0], "scripted: target speed at each distance", unit="m/s")
    script_max_lateral_accel: float = param(
        5.0, "scripted: slow for curves to keep under this", unit="m/s²", min=0.5, max=10.0
    )
    script_anticipation_decel: float = param(
        1.0,
        "scripted: slows before a curve at up to this (0 = brakes when the curve comes in view)",
        unit="m/s²",
        min=0.0,
        max=10.0,
    )
    script_steering_noise_deg: float = param(
        0.0, "scripted: standard deviation of the steering-wheel noise", unit="deg", min=0.0, max=45.0
    )
    script_noise_time_constant_s: float = param(
        0.5, "scripted: correlation time of the noise", unit="s", min=0.01, max=10.0
    )
    script_reaction_lag_s: float = param(0.0, "scripted: delay between seeing and acting", unit="s", min=0.0, max=2.0)
    script_seed: int = param(1, "scripted: seed of the noise RNG", live=False)
    state_timeout_s: float = param(
        0.5, "scripted: neutral controls when no vehicle_state came for this long", unit="s", min=0.05, max=10.0
    )

    def check(self) -> None:
        n = len(self.vibration_speeds)
        if n == 0:
            raise ConfigError("needs at least one entry", "vibration_speeds")
        if len(self.vibration_frequencies_hz) != n or len(self.vibration_magnitudes) != n:
            raise ConfigError(
                "vibration_frequencies_hz and vibration_magnitudes need one entry per speed", "vibration_speeds"
            )
        if any(b < a for a, b in itertools.pairwise(self.vibration_speeds)):
            raise ConfigError("speeds must be ascending", "vibration_speeds")
        if any(f < 0.0 for f in self.vibration_frequencies_hz):
            raise ConfigError("frequencies must be ≥ 0", "vibration_frequencies_hz")
        if any(not 0.0 <= m <= 1.0 for m in self.vibration_magnitudes):
            raise ConfigError("magnitudes must be in 0..1", "vibration_magnitudes")
        d, v = self.script_speed_at_distance, self.script_speeds
        if not d or len(d) != len(v):
            raise ConfigError("script_speeds needs one entry per script_speed_at_distance", "script_speeds")
        if any(b < a for a, b in itertools.pairwise(d)):
            raise ConfigError("distances must be ascending", "script_speed_at_distance")
        if any(not 0.0 <= x <= 70.0 for x in v):
            raise ConfigError("speeds must be in 0..70 m/s", "script_speeds")

    def curve(self) -> VibrationCurve:
        return VibrationCurve(
            tuple(self.vibration_speeds), tuple(self.vibration_frequencies_hz), tuple(self.vibration_magnitudes)
        )

    def style(self) -> DriverStyle:
        return DriverStyle(
            lane=self.script_lane,
            speed_at_distance=tuple(self.script_speed_at_distance),
            speeds=tuple(self.script_speeds),
            max_lateral_accel=self.script_max_lateral_accel,
            anticipation_decel=self.script_anticipation_decel,
            steering_noise_deg=self.script_steering_noise_deg,
            noise_time_constant_s=self.script_noise_time_constant_s,
            reaction_lag_s=self.script_reaction_lag_s,
            seed=self.script_seed,
        )


def _load_profile(name: str) -> MappingProfile:
    try:
        return load_profile(name)
    except ProfileError as exc:
        raise ConfigError(str(exc), "profile") from None


def make_backend(p: InputParams, profile: MappingProfile) -> DeviceBackend:
    if p.backend == "sdl":
        from drivesim.services.input.sdl_backend import SdlBackend

        return SdlBackend(profile, p.device, p.reconnect_interval_s, p.rumble_hold_s)
    from drivesim.services.input.evdev_backend import EvdevBackend

    return EvdevBackend(profile, p.device, p.reconnect_interval_s)


class InputService(Core):
    service = "input"
    params_type = InputParams

    def __init__(self, params: Params, instance: str = "main") -> None:
        super().__init__(params, instance)
        p = self.p
        self.curve = p.curve()
        self.throttle_filter = LowPass(p.throttle_tau_s)
        self.brake_filter = LowPass(p.brake_tau_s, 1.0)
        self.driver: ScriptedDriver | None = None
        self.backend: DeviceBackend | None = None
        self.mapper: Mapper | None = None
        if p.backend == "scripted":
            self.driver = ScriptedDriver(track_for(p.track), VehicleParams(), p.style())
        else:
            profile = _load_profile(p.profile)
            try:
                self.mapper = Mapper(profile, p.backend)
            except ValueError as exc:
                raise ConfigError(str(exc), "profile") from None
            self.backend = make_backend(p, profile)  # opened in start(), not here: config tools build cores too
        # The own timer's grid (from start()); it waits in the shell's loop, so no clock of its own.
        self._ticks: RateKeeper | None = None
        self._last_step_ns: int | None = None
        self._state: VehicleState | None = None
        self._state_stamp_ns = 0
        self._state_recv_ns: int | None = None
        self._next_feedback_ns: int | None = None
        self._fault = ""
        self._last: Controls | None = None

    @property
    def p(self) -> InputParams:
        assert isinstance(self.params, InputParams)
        return self.params

    def inputs(self) -> dict[str, Input]:
        return {"state": Input("vehicle_state", mode="latest", trigger=True)}

    def outputs(self) -> dict[str, Output]:
        return {"controls": Output("controls"), "feedback": Output("wheel_feedback")}

    def start(self, now_ns: int) -> list[tuple[str, Message]]:
        if self.backend is not None:
            self.backend.set_rumble_band((min(self.curve.frequencies_hz), max(self.curve.frequencies_hz)))
            self.backend.open(now_ns)
        self._ticks = RateKeeper(self.p.rate_hz, None, start_ns=now_ns)
        return []

    def next_tick_ns(self) -> int | None:
        """When the own timer's next tick is due (None: not started)."""
        return self._ticks.next_deadline_ns() if self._ticks is not None else None

    def next_wakeup_ns(self, now_ns: int) -> int | None:
        tick = self.next_tick_ns()
        if tick is None or self._state_recv_ns is None or not self._physics_live(now_ns):
            return tick
        # Physics is running: an own tick then only sends the vibration when it is due (the
        # controls go out with each frame), so sleep through the ticks that would do nothing, to
        # the first one on the grid at which the vibration is due or physics would count as gone.
        due = self._state_recv_ns + PHYSICS_LIVE_NS
        if self.p.vibration and self._state is not None:
            if self._next_feedback_ns is None:
                return tick
            due = min(due, self._next_feedback_ns)
        if due <= tick:
            return tick
        assert self._ticks is not None
        period = self._ticks.period_ns
        return tick + -(-(due - tick) // period) * period

    def params_changed(self, changed: dict[str, Any]) -> None:
        p = self.p
        self.throttle_filter.tau_s = p.throttle_tau_s
        self.brake_filter.tau_s = p.brake_tau_s
        if "rate_hz" in changed and self._ticks is not None:
            # The new rate's grid starts at the tick already due, as the old one would have run it.
            self._ticks = RateKeeper(p.rate_hz, None, start_ns=self._ticks.next_deadline_ns())
        self.curve = p.curve()
        if self.backend is not None:
            self.backend.set_rumble_band((min(self.curve.frequencies_hz), max(self.curve.frequencies_hz)))
            if not p.vibration:
                self.backend.vibrate(0.0, 0.0, 0)
        if self.driver is not None:
            self.driver.restyle(p.style())

    # ------------------------------------------------------------ the step

    def step(self, now_ns: int, inbox: Inbox) -> list[tuple[str, Message]]:
        fresh = inbox.fresh("state")
        if fresh is not None:
            self._state = self._plausible(fresh.msg)
            self._state_recv_ns = fresh.recv_ns
            self._state_stamp_ns = fresh.publish_ns
        if self._ticks is not None and now_ns >= self._ticks.next_deadline_ns():
            # Absolute grid: the tick due now is claimed, and with it any slept through
            # (next_wakeup_ns) or missed in a stall (skipped, not made up in a burst).
            self._ticks.take(now_ns)
        if fresh is None and self._physics_live(now_ns):
            # Physics is running: one set of controls per frame is what it reads, so the own
            # timer stays quiet (it is for when no frames arrive) and the recording is not doubled.
            feedback = self._vibration(now_ns)
            return [("feedback", feedback)] if feedback is not None else []
        dt = 0.0 if self._last_step_ns is None else (now_ns - self._last_step_ns) / 1e9
        self._last_step_ns = now_ns
        controls = self._scripted(fresh is not None, now_ns, dt) if self.driver else self._from_device(now_ns, dt)
        if controls.fault != self._fault:
            if controls.fault:
                self.counters.add("faults")
                self.last_error = controls.fault
            elif self.last_error == self._fault:
                self.last_error = ""  # cleared: status must not keep showing a fault that is gone
            self._fault = controls.fault
        self._last = controls
        out: list[tuple[str, Message]] = [("controls", controls)]
        feedback = self._vibration(now_ns)
        if feedback is not None:
            out.append(("feedback", feedback))
        return out

    def _plausible(self, state: VehicleState) -> VehicleState:
        """``state`` with what the driver and the vibration read held to what a car can be:
        speeds and positions clamped, the heading and the distance along a lap wrapped."""
        if (
            0.0 <= state.speed <= MAX_SPEED
            and -MAX_SPEED <= state.vx <= MAX_SPEED
            and -MAX_POSITION <= state.x <= MAX_POSITION
            and -MAX_POSITION <= state.y <= MAX_POSITION
            and -math.pi <= state.heading <= math.pi
            and (self.driver is None or 0.0 <= state.distance < self.driver.track.length)
        ):
            return state  # the checks below, at once: every frame of a drive takes this way
        clamped: dict[str, Any] = {}  # keyword arguments for replace(): float fields only
        for name, bound in (("speed", MAX_SPEED), ("vx", MAX_SPEED), ("x", MAX_POSITION), ("y", MAX_POSITION)):
            value = getattr(state, name)
            lo = 0.0 if name == "speed" else -bound
            if not lo <= value <= bound:
                clamped[name] = min(max(value, lo), bound)
        if not -math.pi <= state.heading <= math.pi:
            clamped["heading"] = math.remainder(state.heading, 2.0 * math.pi)
        if self.driver is not None and not 0.0 <= state.distance < self.driver.track.length:
            clamped["distance"] = state.distance % self.driver.track.length
        if not clamped:
            return state
        self.counters.add("states_clamped")
        self.last_error = f"vehicle_state frame {state.frame}: " + ", ".join(
            f"{name} {getattr(state, name):.6g} out of range, taken as {value:.6g}" for name, value in clamped.items()
        )
        return dataclasses.replace(state, **clamped)

    def _physics_live(self, now_ns: int) -> bool:
        return self._state_recv_ns is not None and now_ns - self._state_recv_ns < PHYSICS_LIVE_NS

    def _filtered(self, throttle: float, brake: float, dt: float) -> tuple[float, float]:
        return self.throttle_filter.step(throttle, dt), self.brake_filter.step(brake, dt)

    def _neutral(self, source: str, fault: str, gear: str, stamp_ns: int, frame: int = -1) -> Controls:
        # A brake is not filtered in: stopping is applied at once, and the filters restart
        # from neutral so controls ramp back in when the device returns.
        self.throttle_filter.reset(0.0)
        self.brake_filter.reset(1.0)
        return Controls(
            frame=frame,
            steering_wheel_angle=0.0,
            throttle=0.0,
            brake=1.0,
            throttle_raw=0.0,
            brake_raw=1.0,
            gear_selector=_GEAR[gear],
            device_stamp_ns=stamp_ns,
            source=source,
            fault=fault,
        )

    def _scripted(self, new_state: bool, now_ns: int, dt: float) -> Controls:
        assert self.driver is not None
        state = self._state
        stale = self._state_recv_ns is None or now_ns - self._state_recv_ns > self.p.state_timeout_s * 1e9
        if state is None or stale:
            return self._neutral("scripted", "no vehicle_state: the scripted driver cannot see the car", "D", 0)
        command = self.driver.observe(state) if new_state else self.driver.command
        throttle, brake = self._filtered(command.throttle, command.brake, dt)
        return Controls(
            frame=state.frame,
            steering_wheel_angle=command.steering_wheel_angle,
            throttle=throttle,
            brake=brake,
            throttle_raw=command.throttle,
            brake_raw=command.brake,
            gear_selector=GearSelector.DRIVE,
            device_stamp_ns=self._state_stamp_ns,  # the driver's "device" is the state it saw
            source="scripted",
        )

    def _from_device(self, now_ns: int, dt: float) -> Controls:
        assert self.backend is not None and self.mapper is not None
        frame = self._state.frame if self._state is not None else -1
        reading = self.backend.poll(now_ns)
        if not reading.connected:
            return self._neutral(self.backend.name, reading.fault or "device not connected", self.mapper.gear, 0, frame)
        m = self.mapper.map(reading)
        throttle, brake = self._filtered(m.throttle, m.brake, dt)
        return Controls(
            frame=frame,
            steering_wheel_angle=m.steering_wheel_angle,
            throttle=throttle,
            brake=brake,
            throttle_raw=m.throttle,
            brake_raw=m.brake,
            gear_selector=_GEAR[m.gear],
            buttons=m.buttons,
            device_stamp_ns=reading.stamp_ns,
            source=self.backend.name,
        )

    def _vibration(self, now_ns: int) -> WheelFeedback | None:
        if not self.p.vibration or self._state is None:
            return None
        if self._next_feedback_ns is not None and now_ns < self._next_feedback_ns:
            return None
        period = round(1e9 / self.p.vibration_rate_hz)
        self._next_feedback_ns = (
            now_ns + period
            if self._next_feedback_ns is None
            else max(self._next_feedback_ns + period, now_ns + period // 2)
        )
        frequency, magnitude = self.curve.at(self._state.speed)
        if self._state.held or self._state.crashed:
            magnitude = 0.0  # a car standing still does not shake
        if self.backend is not None:
            self.backend.vibrate(frequency, magnitude, now_ns)
        return WheelFeedback(frame=self._state.frame, frequency_hz=frequency, magnitude=magnitude)

    def stop(self, now_ns: int) -> list[tuple[str, Message]]:
        if self.backend is not None:
            self.backend.close()
        return []

    def status_detail(self) -> dict[str, Any]:
        detail: dict[str, Any] = {"backend": self.p.backend, "fault": self._fault}
        if self._last is not None:
            detail.update(
                steering_wheel_angle=self._last.steering_wheel_angle,
                throttle=self._last.throttle,
                brake=self._last.brake,
                gear=self._last.gear_selector.value,
            )
        if self.backend is not None:
            detail.update(self.backend.detail())
        if self.mapper is not None:
            detail["profile"] = self.mapper.profile.name
        return detail

"""From raw device values to controls: mapping, dead zones, the pedal low-pass, gear selection,
and the speed-dependent vibration curves. Pure functions and small state, no I/O."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from drivesim.services.input.profile import AxisBinding, ButtonBinding, MappingProfile


def dead_zone(x: float, zone: float) -> float:
    """0 inside ``zone`` at rest, then rescaled so full travel is still 1 (x in 0..1)."""
    if x <= zone:
        return 0.0
    return min(1.0, (x - zone) / (1.0 - zone))


def centred_dead_zone(x: float, zone: float) -> float:
    """The same around centre for a -1..1 axis (steering)."""
    return math.copysign(dead_zone(abs(x), zone), x)


@dataclass
class LowPass:
    """First-order low-pass y += dt/(τ+dt)·(x − y): a backward-Euler RC filter, stable for any
    dt, so the variable step of a service loop is fine. τ = 0 passes the input straight through."""

    tau_s: float
    y: float = 0.0

    def step(self, x: float, dt: float) -> float:
        if self.tau_s <= 0.0:
            self.y = x
        elif dt > 0.0:
            self.y += dt / (self.tau_s + dt) * (x - self.y)
        return self.y

    def reset(self, value: float) -> None:
        self.y = value


def piecewise_linear(x: float, xs: Sequence[float], ys: Sequence[float]) -> float:
    """Linear interpolation through (xs, ys), held flat beyond the ends. ``xs`` ascending."""
    if x <= xs[0]:
        return ys[0]
    for i in range(1, len(xs)):
        if x <= xs[i]:
            x0, x1 = xs[i - 1], xs[i]
            w = (x - x0) / (x1 - x0) if x1 > x0 else 1.0
            return ys[i - 1] + w * (ys[i] - ys[i - 1])
    return ys[-1]


@dataclass(frozen=True)
class VibrationCurve:
    """Vibration frequency and magnitude as piecewise-linear functions of speed."""

    speeds: tuple[float, ...]  # m/s, ascending
    frequencies_hz: tuple[float, ...]
    magnitudes: tuple[float, ...]  # 0..1

    def at(self, speed: float) -> tuple[float, float]:
        speed = abs(speed)
        return piecewise_linear(speed, self.speeds, self.frequencies_hz), piecewise_linear(
            speed, self.speeds, self.magnitudes
        )


def rumble_split(frequency_hz: float, magnitude: float, band_hz: tuple[float, float]) -> tuple[float, float]:
    """Rumble motors have fixed frequencies, so a frequency is rendered as a blend: the bottom
    of ``band_hz`` on the low-frequency motor only, the top on the high-frequency motor only.
    Returns (low, high) intensities, 0..1, summing to ``magnitude``."""
    lo, hi = band_hz
    w = 0.0 if hi <= lo else min(1.0, max(0.0, (frequency_hz - lo) / (hi - lo)))
    m = min(1.0, max(0.0, magnitude))
    return m * (1.0 - w), m * w


def square_wave(frequency_hz: float, magnitude: float, t_s: float) -> float:
    """A constant-force-only wheel vibrates by alternating the force's sign at the frequency."""
    if frequency_hz <= 0.0 or magnitude <= 0.0:
        return 0.0
    return magnitude if (t_s * frequency_hz) % 1.0 < 0.5 else -magnitude


@dataclass
class DeviceReading:
    """What a device backend saw at one poll: raw axis values and buttons held, by its own ids."""

    connected: bool
    axes: dict[int, int] = field(default_factory=dict)
    buttons: set[int] = field(default_factory=set)
    stamp_ns: int = 0  # device event time, ns since the Unix epoch (0 unknown)
    fault: str = ""  # why the device is not usable ('' when connected)


@dataclass
class MappedControls:
    steering_wheel_angle: float  # rad, positive = left
    throttle: float  # after dead zone, before the low-pass
    brake: float
    gear: str
    buttons: list[str]


class Mapper:
    """Applies one profile to one backend's raw readings; remembers the selected gear."""

    def __init__(self, profile: MappingProfile, side: str) -> None:
        self.profile = profile
        self.side = side
        self.gear = profile.initial_gear
        self._held_before: set[int] = set()
        for what, b in (("steering", profile.steering), ("throttle", profile.throttle), ("brake", profile.brake)):
            if b is not None and side not in b.sources:
                raise ValueError(f"profile {profile.name} has no {side} source for {what}")
        if profile.pedals is not None and side not in profile.pedals.sources:
            raise ValueError(f"profile {profile.name} has no {side} source for pedals")

    def _fraction(self, b: AxisBinding, r: DeviceReading) -> float | None:
        src = b.sources[self.side]
        raw = r.axes.get(src.axis)
        return None if raw is None else src.fraction(raw)

    def map(self, r: DeviceReading) -> MappedControls:
        p = self.profile
        f = self._fraction(p.steering, r)
        # fraction 0 = full left, 1 = full right; the angle is positive to the left.
        steer_norm = 0.0 if f is None else centred_dead_zone(1.0 - 2.0 * f, p.steering.dead_zone)
        angle = steer_norm * math.radians(p.steering_range_deg) / 2.0
        throttle = brake = 0.0
        if p.pedals is not None:
            throttle, brake = self._combined(p.pedals, r)
        else:
            assert p.throttle is not None and p.brake is not None
            t, b = self._fraction(p.throttle, r), self._fraction(p.brake, r)
            throttle = 0.0 if t is None else dead_zone(t, p.throttle.dead_zone)
            brake = 0.0 if b is None else dead_zone(b, p.brake.dead_zone)
        self._select_gear(r.buttons)
        names = [n for n, b in p.buttons.items() if self._held(b, r.buttons)]
        return MappedControls(angle, throttle, brake, self.gear, names)

    def _combined(self, b: AxisBinding, r: DeviceReading) -> tuple[float, float]:
        src = b.sources[self.side]
        raw = r.axes.get(src.axis)
        centre = src.low if src.centre is None else src.centre
        if raw is None:
            return 0.0, 0.0
        toward_throttle = src.low - centre
        toward_brake = src.high - centre
        d = raw - centre
        if toward_throttle and d * toward_throttle > 0:
            return dead_zone(min(1.0, d / toward_throttle), b.dead_zone), 0.0
        if toward_brake and d * toward_brake > 0:
            return 0.0, dead_zone(min(1.0, d / toward_brake), b.dead_zone)
        return 0.0, 0.0

    def _held(self, b: ButtonBinding, held: Iterable[int]) -> bool:
        ids = b.sources.get(self.side, ())
        return any(i in ids for i in held)

    def _select_gear(self, held: set[int]) -> None:
        gears = self.profile.gears
        if self.profile.gear_mode == "hold":
            # A shifter: the slot it is in is the gear; out of every slot is Neutral.
            for g in ("R", "D", "N"):
                if g in gears and self._held(gears[g], held):
                    self.gear = g
                    return
            self.gear = "N"
            return
        pressed = held - self._held_before
        self._held_before = set(held)
        for g in ("N", "R", "D"):  # several pressed in one poll: Neutral wins, Drive last
            if g in gears and self._held(gears[g], pressed):
                self.gear = g
                return

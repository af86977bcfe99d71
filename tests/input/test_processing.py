"""Mapping, dead zones, the pedal low-pass, vibration curves and profiles (no devices)."""

from __future__ import annotations

import itertools
import math

import pytest

from drivesim.common.config import ConfigError
from drivesim.services.input.processing import (
    DeviceReading,
    LowPass,
    Mapper,
    VibrationCurve,
    centred_dead_zone,
    dead_zone,
    rumble_split,
    square_wave,
)
from drivesim.services.input.profile import (
    ProfileError,
    load_profile,
    parse_profile,
    profile_to_toml,
    shipped_profiles,
)
from drivesim.services.input.service import InputParams


@pytest.mark.parametrize("tau", [0.05, 0.3, 2.0])
@pytest.mark.parametrize("dt", [0.001, 1 / 120])
def test_low_pass_step_response_reaches_63_percent_at_tau(tau: float, dt: float) -> None:
    f = LowPass(tau)
    t, y = 0.0, 0.0
    trace = []
    while t < 5 * tau:
        y = f.step(1.0, dt)
        t += dt
        trace.append((t, y))
    at_tau = min(trace, key=lambda p: abs(p[0] - tau))[1]
    # The backward-Euler filter's discrete pole differs from e^(-dt/τ) by O(dt/τ).
    assert at_tau == pytest.approx(1 - math.exp(-1), abs=0.5 * dt / tau + 0.005)
    at_3tau = min(trace, key=lambda p: abs(p[0] - 3 * tau))[1]
    assert at_3tau == pytest.approx(1 - math.exp(-3), abs=0.5 * dt / tau + 0.005)
    assert all(b[1] >= a[1] for a, b in itertools.pairwise(trace))  # no overshoot


def test_low_pass_with_variable_steps_matches_the_time_constant() -> None:
    f = LowPass(0.3)
    t = 0.0
    steps = [0.004, 0.0111, 0.007] * 200
    for dt in steps:
        if t + dt > 0.3:
            break
        f.step(1.0, dt)
        t += dt
    assert f.y == pytest.approx(1 - math.exp(-t / 0.3), abs=0.02)


def test_low_pass_zero_tau_is_off_and_zero_dt_holds() -> None:
    f = LowPass(0.0)
    assert f.step(0.7, 0.01) == 0.7
    g = LowPass(0.5, 0.2)
    assert g.step(1.0, 0.0) == 0.2


def test_dead_zones_rescale_to_full_travel() -> None:
    assert dead_zone(0.04, 0.05) == 0.0
    assert dead_zone(1.0, 0.05) == 1.0
    assert dead_zone(0.525, 0.05) == pytest.approx(0.5)
    assert centred_dead_zone(-0.05, 0.1) == 0.0
    assert centred_dead_zone(-0.55, 0.1) == pytest.approx(-0.5)


def test_vibration_frequency_and_magnitude_rise_with_speed() -> None:
    curve = InputParams().curve()
    speeds = [0.0, 2.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 50.0]
    values = [curve.at(v) for v in speeds]
    freqs, mags = [f for f, _ in values], [m for _, m in values]
    assert freqs == sorted(freqs) and mags == sorted(mags)
    assert freqs[-1] > freqs[1] > freqs[0] and mags[-1] > mags[1] > mags[0] == 0.0
    c = VibrationCurve((0.0, 10.0, 20.0), (5.0, 15.0, 25.0), (0.0, 0.4, 0.8))
    assert c.at(5.0) == pytest.approx((10.0, 0.2))  # linear between the table's points
    assert c.at(-15.0) == pytest.approx((20.0, 0.6))  # reversing shakes like driving forward
    assert c.at(99.0) == (25.0, 0.8)  # held flat past the table


def test_rumble_split_and_square_wave() -> None:
    assert rumble_split(10.0, 0.5, (10.0, 40.0)) == (0.5, 0.0)
    assert rumble_split(40.0, 0.5, (10.0, 40.0)) == (0.0, 0.5)
    low, high = rumble_split(25.0, 0.8, (10.0, 40.0))
    assert low == pytest.approx(0.4) and high == pytest.approx(0.4)
    # 20 Hz: the sign flips every half period.
    samples = [square_wave(20.0, 0.3, t / 1000) for t in range(0, 100)]
    assert set(samples) == {0.3, -0.3}
    changes = sum(1 for a, b in itertools.pairwise(samples) if a != b)
    assert changes == 3  # 100 ms of 20 Hz: four half periods of 25 ms
    assert square_wave(0.0, 0.3, 0.01) == 0.0


def test_vibration_params_are_checked() -> None:
    with pytest.raises(ConfigError, match="one entry per speed"):
        InputParams.from_mapping({"vibration_magnitudes": [0.1]})
    with pytest.raises(ConfigError, match="ascending"):
        InputParams.from_mapping(
            {
                "vibration_speeds": [10.0, 5.0],
                "vibration_frequencies_hz": [1.0, 2.0],
                "vibration_magnitudes": [0.1, 0.2],
            }
        )
    with pytest.raises(ConfigError, match=r"0\.\.1"):
        InputParams.from_mapping({"vibration_magnitudes": [0.0, 0.1, 0.2, 0.3, 1.5]})


# ------------------------------------------------------------------ profiles and mapping


def test_g920_profile_maps_inverted_pedals_steering_range_and_gears() -> None:
    p = load_profile("g920")
    m = Mapper(p, "evdev")
    # Wheel at full left, throttle fully pressed (0 on an inverted pedal), brake released (255).
    r = m.map(DeviceReading(True, axes={0x00: 0, 0x01: 0, 0x02: 255}))
    assert r.steering_wheel_angle == pytest.approx(math.radians(450.0))
    assert (r.throttle, r.brake) == (1.0, 0.0)
    r = m.map(DeviceReading(True, axes={0x00: 65535, 0x01: 255, 0x02: 128}))
    assert r.steering_wheel_angle == pytest.approx(-math.radians(450.0))
    assert r.throttle == 0.0 and r.brake == pytest.approx((127 / 255 - 0.03) / 0.97, abs=1e-3)
    assert m.map(DeviceReading(True, axes={0x01: 250})).throttle == 0.0  # inside the dead zone
    # press mode: shifter slot R (BTN_TRIGGER_HAPPY7) selects R, and it stays after release.
    assert m.map(DeviceReading(True, buttons={0x2C6})).gear == "R"
    assert m.map(DeviceReading(True, buttons=set())).gear == "R"
    assert m.map(DeviceReading(True, buttons={0x123})).gear == "N"
    assert m.map(DeviceReading(True, buttons={0x2C0, 0x120})).gear == "D"
    assert m.map(DeviceReading(True, buttons={0x2C0, 0x120})).buttons == ["a"]


def test_combined_pedal_axis_and_hold_mode() -> None:
    base = load_profile("gamepad-stick")
    m = Mapper(base, "sdl")
    assert m.map(DeviceReading(True, axes={4: -32768})).throttle == 1.0
    r = m.map(DeviceReading(True, axes={4: 16384}))
    assert r.throttle == 0.0 and r.brake == pytest.approx((0.5 - 0.05) / 0.95, abs=1e-3)
    assert m.map(DeviceReading(True, axes={4: 100})).brake == 0.0
    data = {
        "name": "shifter",
        "gear_mode": "hold",
        "steering": {"sdl": {"axis": 0, "left": -32768, "right": 32767}},
        "pedals": {"sdl": {"axis": 1, "throttle": -32768, "centre": 0, "brake": 32767}},
        "gears": {"D": {"sdl": [12, 13]}, "R": {"sdl": 18}},
    }
    h = Mapper(parse_profile(data), "sdl")
    assert h.map(DeviceReading(True, buttons={13})).gear == "D"
    assert h.map(DeviceReading(True, buttons=set())).gear == "N"  # shifter out of every slot
    assert h.map(DeviceReading(True, buttons={18})).gear == "R"


def test_every_shipped_profile_loads_and_round_trips_through_toml() -> None:
    names = shipped_profiles()
    assert {"g920", "gamepad", "gamepad-stick"} <= set(names)
    for name in names:
        p = load_profile(name)
        again = parse_profile(__import__("tomllib").loads(profile_to_toml(p)), p.source)
        assert again == p


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ({"name": ""}, "'name' is required"),
        ({"steering": {"dead_zone": 0.1}}, "neither an sdl nor an evdev"),
        ({"gear_mode": "auto"}, "gear_mode"),
        ({"gears": {"P": {"sdl": [1]}}}, "only have D, N and R"),
        ({"throttle": {"evdev": {"code": "ABS_NOPE", "released": 0, "pressed": 1}}}, "unknown code"),
        ({"brake": {"sdl": {"axis": 2, "released": "up", "pressed": 1}}}, "integer raw value"),
    ],
)
def test_bad_profiles_say_what_is_wrong(change: dict, words: str) -> None:
    data = __import__("tomllib").loads(profile_to_toml(load_profile("g920")))
    data.update(change)
    with pytest.raises(ProfileError, match=words):
        parse_profile(data, "bad.toml")


def test_unknown_profile_names_the_shipped_ones() -> None:
    with pytest.raises(ProfileError, match="g920"):
        load_profile("nosuch")
    with pytest.raises(ConfigError, match="profile"):
        from drivesim.services.input.service import InputService

        InputService(InputParams.from_mapping({"backend": "sdl", "profile": "nosuch"}))

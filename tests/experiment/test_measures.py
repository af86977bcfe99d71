"""Driving measures per lap against values worked out by hand from small synthetic traces, and
the engine putting a lap's measures (only that lap's samples) into its trial_end record."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivesim.common.messages import PhysicsEvent, PhysicsEventKind, VehicleState
from drivesim.services.experiment.engine import Engine
from drivesim.services.experiment.measures import (
    LaneGeometry,
    LapTrace,
    butterworth_lowpass,
    count_reversals,
    lane_exceedances,
    stationary_points,
    steering_reversals,
)
from drivesim.services.experiment.protocol import parse_protocol
from drivesim.services.physics.core import PhysicsCore
from drivesim.services.physics.service import state_message

S = 1_000_000_000
LANE = LaneGeometry(centre_offset=5.4, lane_width=3.6, body_width=1.8)  # the centre may stray 0.9 m


def test_sdlp_and_speed_are_sample_sds_over_the_lap() -> None:
    trace = LapTrace(LANE, steering_ratio=10.0)
    for i, (y, v) in enumerate([(5.5, 20.0), (5.3, 22.0), (5.7, 24.0), (5.1, 26.0)]):
        trace.add(i * 0.5, y, v, 0.0)
    m = trace.measures()
    # Lateral offsets about their mean 5.4: ±0.1, ±0.3 → SD = sqrt((0.01+0.01+0.09+0.09)/3).
    assert m["sdlp_m"] == pytest.approx(math.sqrt(0.2 / 3), abs=1e-4)
    assert m["speed_mean"] == pytest.approx(23.0)
    # Speeds about 23: ±1, ±3 → SD = sqrt(20/3).
    assert m["speed_sd"] == pytest.approx(math.sqrt(20 / 3), abs=1e-3)
    assert m["measured_s"] == pytest.approx(2.0)  # 4 samples of 0.5 s
    assert m["lane_exceedances"] == 0


def test_lane_exceedances_count_episodes_of_the_body_outside_the_lane() -> None:
    # Inside, over the left edge for two samples, back, over the right edge, back; 0.9 m is the room.
    lateral = [5.4, 6.4, 6.4, 5.4, 4.4, 5.4, 6.29]
    assert lane_exceedances(lateral, LANE) == (2, 3)
    # Out from the first sample: counts once.
    assert lane_exceedances([3.0, 3.0, 5.4], LANE) == (1, 2)


def test_stationary_points_are_the_first_sample_and_the_interior_extrema() -> None:
    # As Markkula & Engström's implementation takes them: its derivative starts at zero, so the
    # first sample is one; the last is not.
    assert stationary_points([0, 1, 2, 1, 0]) == [0, 2]
    assert stationary_points([0, 1, 1, 0, 0, 1]) == [0, 1, 3]  # a flat top counts at its start
    assert stationary_points([0, 1, 2, 3]) == [0]
    assert stationary_points([5]) == []


def test_reversals_need_the_gap_and_count_each_direction() -> None:
    # Stationary points 0 (the start), 3, 2, 2.5, -1, 0, -0.5 (the last sample, 4, is an end):
    # 0 → 3 up by 3°, 3 → -1 down by 4°; nothing else moves by more than 2° from its extreme.
    assert count_reversals([0, 3, 2, 2.5, -1, 0, -0.5, 4], gap_deg=2.0) == 2
    # Stationary points 0, 3, -1, 3, -1: up, down, up, down.
    assert count_reversals([0, 3, -1, 3, -1, 0], gap_deg=2.0) == 4
    # The same with a gap of 5°: none.
    assert count_reversals([0, 3, -1, 3, -1, 0], gap_deg=5.0) == 0
    # Moving by exactly the gap is not a reversal: by more than it is.
    assert count_reversals([0, 2, 0, 2], gap_deg=2.0) == 0
    assert count_reversals([0, 2.01, 0, 2], gap_deg=2.0) == 2


def test_a_slow_sine_reverses_at_every_extreme() -> None:
    rate = 90.0
    n = int(60 * rate)
    big = [10.0 * math.sin(2 * math.pi * 0.1 * i / rate) for i in range(n)]
    # 0.1 Hz over 60 s: 12 extrema (6 peaks, 6 troughs) after the start at 0; each is 10° or 20°
    # from the one before, past the 3° gap: 12 reversals.
    assert steering_reversals(big, 1 / rate) == 12
    small = [0.8 * math.sin(2 * math.pi * 0.1 * i / rate) for i in range(n)]
    assert steering_reversals(small, 1 / rate) == 0  # 1.6° peak to peak is below the 3° gap


def test_reversal_rate_is_per_minute_of_samples_and_uses_the_wheel_angle() -> None:
    rate = 50.0
    ratio = 16.0
    trace = LapTrace(LANE, steering_ratio=ratio)
    for i in range(int(30 * rate)):  # 30 s at 0.2 Hz: the start and 12 extrema, 12 reversals
        wheel_deg = 6.0 * math.sin(2 * math.pi * 0.2 * i / rate)
        trace.add(i / rate, 5.4, 25.0, math.radians(wheel_deg) / ratio)
    m = trace.measures()
    assert m["steering_reversals"] == 12
    assert m["steering_reversal_rate_per_min"] == pytest.approx(12 / 0.5, abs=1e-3)


def test_the_filter_keeps_a_constant_and_halves_the_cutoff_frequency() -> None:
    assert butterworth_lowpass([2.5] * 100, 0.01, 0.6) == pytest.approx([2.5] * 100)
    rate = 200.0
    xs = [math.sin(2 * math.pi * 0.6 * i / rate) for i in range(int(40 * rate))]
    ys = butterworth_lowpass(xs, 1 / rate, 0.6)
    middle = ys[len(ys) // 4 : 3 * len(ys) // 4]
    # Butterworth: |H(fc)| = 1/sqrt(2) per pass; forwards and backwards: 1/2.
    assert max(middle) == pytest.approx(0.5, abs=0.01)


@given(st.lists(st.floats(-50, 50), min_size=0, max_size=60), st.floats(0.5, 10.0))
def test_reversals_never_exceed_the_stationary_points(angles: list[float], gap: float) -> None:
    n = count_reversals(angles, gap)
    assert 0 <= n <= max(0, len(stationary_points(angles)) - 1)


# ------------------------------------------------------------------ through the engine

ONE_LAP = """
name = "one"
[[phase]]
name = "laps"
kind = "drive"
laps = 1
[[phase]]
name = "post"
kind = "post_exposure"
"""


def vehicle(frame: int, lateral: float, speed: float, held: bool = False) -> VehicleState:
    base = PhysicsCore().state
    return state_message(
        dataclasses.replace(
            base, frame=frame, sim_time=frame / 10, lateral_offset=lateral, speed=speed, held=held, steer_angle=0.0
        )
    )


def test_a_laps_measures_go_into_its_trial_end_from_its_own_samples_only() -> None:
    engine = Engine(parse_protocol(ONE_LAP), "P01-s1", "P01", lane=LANE, steering_ratio=15.0)
    engine.begin(0)
    states = [
        vehicle(1, 0.0, 0.0, held=True),  # before the release: not the lap's
        vehicle(2, 5.4, 10.0),
        vehicle(3, 6.5, 20.0),  # out of the lane
        vehicle(4, 5.4, 30.0),
        vehicle(5, 9.9, 99.0),  # after the frame of the lap event: not the lap's
    ]
    lap = PhysicsEvent(kind=PhysicsEventKind.LAP, frame=4, sim_time=0.4, lap=1, lap_time=0.3)
    engine.step(1 * S, [lap], states[-1], states)
    trial_end = next(r for r in engine.take_records() if r["type"] == "trial_end")
    m = trial_end["measures"]
    assert m["speed_mean"] == pytest.approx(20.0)
    assert m["speed_sd"] == pytest.approx(10.0)
    lateral = [5.4, 6.5, 5.4]
    mean = sum(lateral) / 3
    assert m["sdlp_m"] == pytest.approx(math.sqrt(sum((y - mean) ** 2 for y in lateral) / 2), abs=1e-4)
    assert m["lane_exceedances"] == 1 and m["lane_exceedance_s"] == pytest.approx(0.1)
    assert m["measured_s"] == pytest.approx(0.3)

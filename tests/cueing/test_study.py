"""The paper's algorithm, driven directly with synthetic states: direct tilt, centrifugal roll,
grade, yaw washout with a sub-threshold return, bumpless priming."""

from __future__ import annotations

import itertools
import math

import pytest

from drivesim.common.messages import Pose
from drivesim.services.cueing.base import GRAVITY, PlatformLimits

from .states import DT, ZERO_POSE, build, drive, fit_sine, vehicle_state

LIMITS = PlatformLimits.from_degrees()


def test_a_step_of_longitudinal_acceleration_steps_pitch_at_once_in_proportion() -> None:
    algo = build("study", pitch_gain=0.4)
    algo.prime([vehicle_state(0)], ZERO_POSE)
    assert algo.step(vehicle_state(1), DT).pitch == 0.0
    speeding_up = algo.step(vehicle_state(2, ax=1.0), DT)
    assert speeding_up.pitch == pytest.approx(0.4 * 1.0 / GRAVITY, rel=1e-12)  # the same frame, no lag
    assert speeding_up.pitch > 0  # nose up: pressed into the seat back
    assert algo.step(vehicle_state(3, ax=0.5), DT).pitch == pytest.approx(0.4 * 0.5 / GRAVITY, rel=1e-12)
    braking = algo.step(vehicle_state(4, ax=-1.2), DT)
    assert braking.pitch == pytest.approx(-0.4 * 1.2 / GRAVITY, rel=1e-12)  # nose down: into the belt
    assert braking.roll == 0.0 and braking.yaw == 0.0


def test_a_left_turn_rolls_right_side_down_from_the_centrifugal_term() -> None:
    algo = build("study", lateral_gain=0.0, centrifugal_gain=0.5)  # roll from speed × yaw rate alone
    algo.prime([vehicle_state(0)], ZERO_POSE)
    pose = algo.step(vehicle_state(1, vx=20.0, yaw_rate=0.05, ay=1.0), DT)
    assert pose.roll == pytest.approx(0.5 * 20.0 * 0.05 / GRAVITY, rel=1e-12)
    right_turn = algo.step(vehicle_state(2, vx=20.0, yaw_rate=-0.05, ay=-1.0), DT)
    assert right_turn.roll < 0


def test_equal_lateral_and_centrifugal_gains_render_the_lateral_acceleration() -> None:
    algo = build("study", lateral_gain=0.3, centrifugal_gain=0.3)
    algo.prime([vehicle_state(0)], ZERO_POSE)
    pose = algo.step(vehicle_state(1, vx=15.0, yaw_rate=0.04, ay=0.9), DT)  # 0.6 centripetal + 0.3 slip
    assert pose.roll == pytest.approx(0.3 * 0.9 / GRAVITY, rel=1e-12)


def test_road_grade_passes_through_to_pitch_only_when_asked() -> None:
    on, off = build("study"), build("study", grade_gain=0.0)
    for algo in (on, off):
        algo.prime([vehicle_state(0)], ZERO_POSE)
    climbing = vehicle_state(1, road_pitch=0.03)
    assert on.step(climbing, DT).pitch == pytest.approx(0.03, rel=1e-12)
    assert off.step(climbing, DT).pitch == 0.0


def test_sine_acceleration_gives_in_phase_pitch_with_the_set_gain() -> None:
    algo = build("study", pitch_gain=0.3)
    omega = 2.0
    times, poses = drive(algo, lambda t: {"ax": 1.0 * math.sin(omega * t)}, 20.0)
    amplitude, phase = fit_sine(times, [p.pitch for p in poses], omega)
    assert amplitude == pytest.approx(0.3 / GRAVITY, rel=1e-3)
    assert abs(phase) < math.radians(0.5)  # no filtering, no lag


def test_yaw_washes_out_and_returns_to_centre_below_the_threshold_after_a_sustained_turn() -> None:
    algo = build("study")
    r0 = 0.3  # rad/s: a tight curve
    _times, poses = drive(algo, lambda t: {"yaw_rate": r0 if t >= 1.0 else 0.0, "ay": 6.0 if t >= 1.0 else 0.0}, 40.0)
    yaws = [p.yaw for p in poses]
    peak = max(yaws)
    i_peak = yaws.index(peak)
    assert peak > math.radians(2)  # a clear yaw-left onset
    rates = [(b - a) / DT for a, b in itertools.pairwise(yaws[i_peak:])]
    assert min(rates) >= -math.radians(1.0) * (1 + 1e-9)  # the return never exceeds 1 deg/s
    assert max(rates) <= 1e-12  # and it only returns, no second onset
    assert abs(yaws[-1]) < math.radians(0.1)  # back at centre while the turn continues
    assert max(abs(y) for y in yaws) <= LIMITS.yaw.hi


def test_yaw_onset_stays_inside_the_limit_and_unwinds_without_dead_time() -> None:
    algo = build("study", yaw_gain=2.0, yaw_highpass_s=30.0)  # far more than ±10° of yaw wanted
    _times, poses = drive(algo, lambda t: {"yaw_rate": 1.0 if 1.0 <= t < 20.0 else 0.0}, 21.0)
    yaws = [p.yaw for p in poses]
    assert max(yaws) < LIMITS.yaw.hi
    assert max(yaws) > 0.95 * LIMITS.yaw.hi
    assert yaws[-1] < yaws[round(20.0 / DT) - 2] - math.radians(0.5)  # moving back once the turn ends


def test_priming_from_a_delivered_pose_starts_there_and_fades_to_the_cue() -> None:
    algo = build("study", pitch_gain=0.4, lateral_gain=0.5, centrifugal_gain=0.5)
    cruising = {"ax": 0.8, "yaw_rate": 0.1, "vx": 20.0, "ay": 2.0}
    recent = [vehicle_state(k, **cruising) for k in range(10)]
    delivered = Pose(pitch=math.radians(-2.0), roll=math.radians(3.0), yaw=math.radians(4.0))
    algo.prime(recent, delivered)
    first = algo.step(vehicle_state(10, **cruising), DT)
    step_cap = math.radians(2.0) * DT * 1.01  # the blend's rate cap; the yaw high-pass starts at rest
    assert abs(first.pitch - delivered.pitch) <= step_cap
    assert abs(first.roll - delivered.roll) <= step_cap
    assert abs(first.yaw - delivered.yaw) <= math.radians(1.0) * DT * 1.01
    poses = [algo.step(vehicle_state(k, **cruising), DT) for k in range(11, 11 + 10 * 90)]
    assert poses[-1].pitch == pytest.approx(LIMITS.pitch.soft(0.4 * 0.8 / GRAVITY), abs=1e-5)
    assert poses[-1].roll == pytest.approx(LIMITS.roll.soft(0.5 * 2.0 / GRAVITY), abs=1e-5)
    moves = [abs(b.pitch - a.pitch) for a, b in itertools.pairwise([first, *poses])]
    assert max(moves) <= step_cap


def test_a_hard_brake_saturates_softly_at_the_nose_down_limit() -> None:
    algo = build("study", pitch_gain=0.4)
    algo.prime([vehicle_state(0)], ZERO_POSE)
    decels = (1.0, 1.6, 2.0, 2.4, 30.0, 1e6)  # m/s²: linear, then into the soft band, then a crash
    pitches = [algo.step(vehicle_state(k, ax=-a), DT).pitch for k, a in enumerate(decels, 1)]
    assert pitches[0] == pytest.approx(-0.4 * 1.0 / GRAVITY)
    assert all(b < a for a, b in itertools.pairwise(pitches[:4]))  # still graded near the edge
    assert all(b <= a for a, b in itertools.pairwise(pitches))
    assert all(p > LIMITS.pitch.lo for p in pitches)
    assert pitches[-1] == pytest.approx(LIMITS.pitch.lo, abs=math.radians(0.02))

"""Properties over arbitrary inputs (hypothesis): the tilt-rate limit holds, the output stays inside
the platform limits and finite, the study yaw returns below threshold, priming is bumpless."""

from __future__ import annotations

import itertools
import math

from hypothesis import given, settings
from hypothesis import strategies as st

from drivesim.common.messages import Pose
from drivesim.services.cueing.base import PlatformLimits
from drivesim.services.cueing.classical import ClassicalWashout

from .states import DT, ZERO_POSE, build, vehicle_state

LIMITS = PlatformLimits.from_degrees()
finite = st.floats(allow_nan=False, allow_infinity=False)
plausible_accel = st.floats(-30.0, 30.0)
step_dt = st.floats(1e-4, 0.25)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(st.one_of(plausible_accel, finite), st.one_of(plausible_accel, finite), step_dt), max_size=400)
)
def test_classical_never_exceeds_its_tilt_rate_limit(seq: list[tuple[float, float, float]]) -> None:
    algo = build("classical")
    assert isinstance(algo, ClassicalWashout)
    algo.prime([vehicle_state(0)], ZERO_POSE)
    cap = math.radians(3.0)
    prev = Pose(pitch=0.0, roll=0.0, yaw=0.0)
    prev_tilt = (0.0, 0.0)
    t = 0.0
    for k, (ax, ay, dt) in enumerate(seq, 1):
        t += dt
        pose = algo.step(vehicle_state(k, sim_time=t, ax=ax, ay=ay), dt)
        tilt = (algo.tilt_pitch.angle, algo.tilt_roll.angle)
        limit = cap * dt * (1 + 1e-9) + 1e-15
        # The tilt channel itself, and (on a level road, no rotational input) the output.
        assert abs(tilt[0] - prev_tilt[0]) <= limit and abs(tilt[1] - prev_tilt[1]) <= limit
        assert abs(pose.pitch - prev.pitch) <= limit and abs(pose.roll - prev.roll) <= limit
        prev, prev_tilt = pose, tilt


state_fields = st.fixed_dictionaries(
    {
        name: finite
        for name in ("ax", "ay", "az", "fx", "fy", "vx", "speed", "yaw_rate", "road_pitch", "road_roll", "sim_time")
    }
)


@settings(max_examples=80, deadline=None)
@given(st.sampled_from(["study", "classical"]), st.lists(st.tuples(state_fields, step_dt), min_size=1, max_size=120))
def test_output_stays_inside_the_platform_limits_and_finite_for_any_finite_input(
    name: str, seq: list[tuple[dict[str, float], float]]
) -> None:
    algo = build(name)
    algo.prime([vehicle_state(0, **seq[0][0])], ZERO_POSE)
    for k, (fields, dt) in enumerate(seq, 1):
        pose = algo.step(vehicle_state(k, **fields), dt)
        for value, axis in ((pose.pitch, LIMITS.pitch), (pose.roll, LIMITS.roll), (pose.yaw, LIMITS.yaw)):
            assert math.isfinite(value)
            assert axis.lo <= value <= axis.hi


@settings(max_examples=40, deadline=None)
@given(st.floats(0.02, 3.0), st.sampled_from([1.0, -1.0]), st.floats(5.0, 40.0), st.floats(0.5, 2.0))
def test_study_yaw_returns_to_centre_below_threshold_during_any_sustained_turn(
    r0: float, direction: float, turn_s: float, yaw_gain: float
) -> None:
    algo = build("study", yaw_gain=yaw_gain)
    algo.prime([vehicle_state(0)], ZERO_POSE)
    yaws = [algo.step(vehicle_state(k, yaw_rate=direction * r0), DT).yaw for k in range(1, round(turn_s / DT))]
    signed = [direction * y for y in yaws]
    i_peak = signed.index(max(signed))
    returns = [(b - a) / DT for a, b in itertools.pairwise(signed[i_peak:])]
    assert all(-math.radians(1.0) * (1 + 1e-9) <= r <= 1e-12 for r in returns)
    assert all(s >= 0.0 for s in signed)  # a left turn never yaws the seat right


delivered_poses = st.builds(
    Pose,
    pitch=st.floats(LIMITS.pitch.lo * 0.95, LIMITS.pitch.hi * 0.95),
    roll=st.floats(LIMITS.roll.lo * 0.95, LIMITS.roll.hi * 0.95),
    yaw=st.floats(LIMITS.yaw.lo * 0.95, LIMITS.yaw.hi * 0.95),
)


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(["study", "classical"]), delivered_poses, plausible_accel, plausible_accel, st.floats(-1, 1))
def test_priming_starts_the_output_at_the_delivered_pose(
    name: str, delivered: Pose, ax: float, ay: float, yaw_rate: float
) -> None:
    algo = build(name)
    fields = {"ax": ax, "ay": ay, "yaw_rate": yaw_rate, "vx": 20.0}
    algo.prime([vehicle_state(k, **fields) for k in range(5)], delivered)
    first = algo.step(vehicle_state(5, **fields), DT)
    # No jump: at most one frame of the slowest sub-threshold motion (3 deg/s) away from where it was.
    cap = math.radians(3.0) * DT * 1.01
    assert abs(first.pitch - delivered.pitch) <= cap
    assert abs(first.roll - delivered.roll) <= cap
    assert abs(first.yaw - delivered.yaw) <= cap

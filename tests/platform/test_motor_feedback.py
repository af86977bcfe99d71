"""The platform's motor-feedback filter, held to filterpy's KalmanFilter with the same model.

The safety loop runs a closed-form two-state filter (filterpy's matrix version was too slow
there); these tests make sure it is still the same Kalman filter, and that it tracks a motor.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import KalmanFilter
from hypothesis import given, settings
from hypothesis import strategies as st

from drivesim.services.platform.core import (
    FEEDBACK_ACCEL_VAR,
    FEEDBACK_INITIAL_VAR,
    FEEDBACK_MEASUREMENT_VAR,
    _MotorFeedback,
)

NS = 1_000_000_000


def _filterpy_track(readings: list[tuple[int, float]]) -> KalmanFilter:
    """The same model through filterpy's textbook matrices (dt clamped as the platform does)."""
    (t0, z0), rest = readings[0], readings[1:]
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.x = np.array([[z0], [0.0]])
    kf.P = np.diag(FEEDBACK_INITIAL_VAR)
    kf.H = np.array([[1.0, 0.0]])
    kf.R = np.array([[FEEDBACK_MEASUREMENT_VAR]])
    last = t0
    for t, z in rest:
        dt = min(1.0, max(1e-4, (t - last) / NS))
        last = t
        kf.F = np.array([[1.0, dt], [0.0, 1.0]])
        kf.Q = np.array([[0.25 * dt**4, 0.5 * dt**3], [0.5 * dt**3, dt**2]]) * FEEDBACK_ACCEL_VAR
        kf.predict()
        kf.update(np.array([[z]]))
    return kf


def _close(a: float, b: float, scale: float) -> bool:
    return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9 * scale)


readings = st.lists(
    st.tuples(
        st.integers(min_value=0, max_value=3 * NS // 2),  # gap before this reading (clamped below 0.1 ms)
        st.integers(min_value=0, max_value=255).map(float),  # 8-bit read-back counts
    ),
    min_size=1,
    max_size=60,
)


@settings(max_examples=300, deadline=None)
@given(readings)
def test_the_closed_form_filter_is_filterpys_kalman_filter(gaps: list[tuple[int, float]]) -> None:
    t = 0
    timed = []
    for gap, z in gaps:
        t += gap
        timed.append((t, z))
    fb = _MotorFeedback()
    for t, z in timed:
        fb.update(t, z)
    kf = _filterpy_track(timed)
    assert fb.position is not None and fb.velocity is not None
    assert _close(fb.position, float(kf.x[0, 0]), 255.0), (fb.position, kf.x)
    velocity_scale = 255.0 / 1e-4
    assert _close(fb.velocity, float(kf.x[1, 0]), velocity_scale), (fb.velocity, kf.x)
    ours = [[fb.p00, fb.p01], [fb.p10, fb.p11]]
    scale = float(np.max(np.abs(kf.P))) + 1.0
    for i in range(2):
        for j in range(2):
            assert _close(ours[i][j], float(kf.P[i, j]), scale), (ours, kf.P)


def test_nothing_is_estimated_before_the_first_reading() -> None:
    fb = _MotorFeedback()
    assert fb.position is None and fb.velocity is None
    fb.update(5 * NS, 100.0)
    assert fb.position == 100.0 and fb.velocity == 0.0


def test_it_follows_a_motor_moving_at_constant_speed() -> None:
    # 60 counts/s read every 20 ms, quantised to whole counts as the firmware reports them.
    fb = _MotorFeedback()
    speed = 60.0
    for k in range(100):
        t = k * NS // 50
        fb.update(t, float(round(40.0 + speed * t / NS)))
    assert fb.velocity is not None and fb.position is not None
    assert abs(fb.velocity - speed) < 10.0
    assert abs(fb.position - (40.0 + speed * 99 / 50)) < 2.0

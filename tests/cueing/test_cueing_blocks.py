"""The shared building blocks: soft limit, filters, tilt tracker, registry."""

from __future__ import annotations

import itertools
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivesim.services.cueing.base import (
    AxisLimit,
    FirstOrderHighPass,
    PlatformLimits,
    SecondOrder,
    TiltTracker,
    approach_zero,
    load_algorithm,
    soft_limit,
)
from drivesim.services.cueing.classical import ClassicalWashout
from drivesim.services.cueing.study import StudyCueing

finite = st.floats(allow_nan=False, allow_infinity=False)


def test_soft_limit_is_identity_below_the_knee_and_bends_into_the_limit() -> None:
    lo, hi, knee = -0.1, 0.2, 0.8
    for x in (-0.08, -0.01, 0.0, 0.05, 0.16):
        assert soft_limit(x, lo, hi, knee) == x
    assert 0.16 < soft_limit(0.2, lo, hi, knee) < 0.2
    assert soft_limit(10.0, lo, hi, knee) == pytest.approx(0.2, abs=1e-12)
    assert soft_limit(-10.0, lo, hi, knee) == pytest.approx(-0.1, abs=1e-12)
    assert -0.1 < soft_limit(-0.1, lo, hi, knee) < -0.08  # asymmetric sides
    # Continuous slope at the knee (no kink a driver would feel).
    eps = 1e-7
    assert (soft_limit(0.16 + eps, lo, hi, knee) - 0.16) / eps == pytest.approx(1.0, abs=1e-5)


@given(finite, finite, st.floats(0.0, 0.95))
def test_soft_limit_never_passes_the_limit_and_never_speeds_up(x: float, y: float, knee: float) -> None:
    lo, hi = math.radians(-4.4), math.radians(6.6)
    a, b = soft_limit(x, lo, hi, knee), soft_limit(y, lo, hi, knee)
    assert lo <= a <= hi and lo <= b <= hi
    assert abs(a - b) <= abs(x - y) * (1 + 1e-9) + 1e-15  # slope ≤ 1
    if x <= y:
        assert a <= b  # monotonic


@given(st.floats(math.radians(-4.39), math.radians(6.59)), st.floats(0.0, 0.95))
def test_inverse_soft_limit_round_trips_inside_the_headroom(y: float, knee: float) -> None:
    axis = AxisLimit(math.radians(-4.4), math.radians(6.6), knee)
    back = axis.soft(axis.inverse(y))
    start, width = (knee * axis.hi, axis.hi * (1 - knee)) if y >= 0 else (knee * axis.lo, axis.lo * (1 - knee))
    if abs(y - start) <= abs(width) * 0.99 or abs(y) <= abs(start):
        assert back == pytest.approx(y, abs=1e-12)
    else:  # beyond the usable headroom: clamped just short of the limit
        assert abs(back) <= abs(y)


def test_platform_limits_default_to_the_h3() -> None:
    lim = PlatformLimits.from_degrees()
    assert (math.degrees(lim.pitch.lo), math.degrees(lim.pitch.hi)) == pytest.approx((-4.4, 6.6))
    assert math.degrees(lim.roll.hi) == pytest.approx(9.0) and math.degrees(lim.yaw.lo) == pytest.approx(-10.0)
    assert lim.roll.raw_hi > lim.roll.hi and lim.roll.soft(lim.roll.raw_hi) < lim.roll.hi


def test_second_order_lowpass_settles_critically_damped_without_overshoot() -> None:
    lp = SecondOrder(omega=1.0, zeta=1.0, gain=1.0)
    dt, ys = 0.01, []
    for _ in range(2000):
        lp.step(2.0, dt)
        ys.append(lp.x)
    assert max(ys) <= 2.0 + 1e-9 and ys[-1] == pytest.approx(2.0, abs=1e-6)
    # Step response of ω²/(s+ω)²: 1 − (1 + ωt)e^{−ωt}; at t = 1 s that is 0.2642.
    assert ys[99] / 2.0 == pytest.approx(1 - 2 * math.exp(-1), abs=2e-3)


def test_angle_highpass_of_a_rate_step_peaks_and_returns() -> None:
    hp = SecondOrder(omega=0.5, zeta=1.0, gain=1.0)
    dt, ys = 0.01, []
    for _ in range(6000):
        hp.step(0.4, dt)
        ys.append(hp.v)
    peak = max(ys)
    assert peak == pytest.approx(0.4 / (math.e * 0.5), rel=1e-2)  # r0/(e·ω) at t = 1/ω
    assert ys.index(peak) * dt == pytest.approx(2.0, abs=0.05)
    assert abs(ys[-1]) < 1e-3


def test_filters_primed_in_steady_state_stay_put() -> None:
    lp, hp, hp1 = SecondOrder(0.8, 1.0, 0.64), SecondOrder(0.5, 1.0, 1.0), FirstOrderHighPass(2.0)
    lp.prime(1.5)
    hp.prime(0.3)
    hp1.prime(0.3)
    for _ in range(100):
        lp.step(1.5, 0.011)
        hp.step(0.3, 0.011)
        assert hp1.step(0.3, 0.011) == 0.0
    assert lp.x == pytest.approx(1.5, abs=1e-12) and hp.v == pytest.approx(0.0, abs=1e-12)


def test_tilt_tracker_respects_rate_and_acceleration_and_stops_on_target() -> None:
    tracker = TiltTracker(max_rate=math.radians(3), max_accel=math.radians(6))
    dt, angles, rates = 1 / 90, [], []
    for _ in range(900):
        angles.append(tracker.step(0.1, dt))
        rates.append(tracker.rate)
    assert max(abs(r) for r in rates) <= math.radians(3) + 1e-15
    steps = [b - a for a, b in itertools.pairwise(rates)]
    assert max(abs(s) for s in steps) <= math.radians(6) * dt + 1e-12
    assert max(angles) <= 0.1 + 1e-6 and angles[-1] == pytest.approx(0.1, abs=1e-6)


def test_approach_zero_is_exponential_near_centre_and_rate_capped_far_away() -> None:
    assert approach_zero(0.001, 0.01, 1.0, 0.1) == pytest.approx(0.001 * math.exp(-0.01))
    assert approach_zero(1.0, 0.01, 1.0, 0.1) == pytest.approx(1.0 - 0.1 * 0.01)
    assert approach_zero(-1.0, 0.01, 1.0, 0.1) == pytest.approx(-1.0 + 0.1 * 0.01)


def test_registry_resolves_names_and_module_paths() -> None:
    assert load_algorithm("study") is StudyCueing
    assert load_algorithm("classical") is ClassicalWashout
    assert load_algorithm("drivesim.services.cueing.classical:ClassicalWashout") is ClassicalWashout
    with pytest.raises(LookupError, match="known: classical, study"):
        load_algorithm("mpc")
    with pytest.raises(LookupError, match="not a CueingAlgorithm"):
        load_algorithm("drivesim.services.cueing.base:soft_limit")
    with pytest.raises(LookupError, match="cannot import"):
        load_algorithm("no.such.module:Thing")

"""The limiter's braking-path simulations are the braking law B iterated, bit for bit.

``MotionLimiter._path`` and ``_rest_offset`` inline B (``_brake``) for speed: they take the
terminal rule's last two frames at once and compute B's release term (a square root) only where
it may be the largest. Neither may change a single float: here both are checked against plain
iteration of ``_brake`` frame by frame, under the rules ``_path`` documents (corridor, rate cap,
acceleration limit, exact rest within the horizon), on random states and limits and on states
whose braking ends exactly at the horizon.
"""

from __future__ import annotations

import math
import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from drivesim.services.platform.envelope import EnvelopeLimits, MotionLimiter
from drivesim.services.platform.kinematics import KinematicsConfig
from tests.platform.example_budget import examples

GEOMETRY = KinematicsConfig().geometry
# At 50 °/s² and 1 ms frames a full-rate stop needs more than the 400 frames simulated at most.
HORIZON_BOUND = EnvelopeLimits(accel_max_deg_s2=50.0, frame_period_s=0.001)


def iterated_path(lim: MotionLimiter, axis: int, x: float, d1: float, d2: float) -> tuple[float, ...] | None:
    """B stepped frame by frame through ``_brake``, judged and summarised by the rules of
    ``_path`` (its extremes kept as it keeps them, so even the sign of a zero must agree)."""
    lo, hi, vcap, a = lim._blo[axis], lim._bhi[axis], lim._vcap[axis], lim._a
    if not (lo <= x <= hi and -vcap <= d1 <= vcap and -a <= d2 <= a):
        return None
    mn = mx = x
    peak = d1 if d1 >= 0.0 else -d1
    for _ in range(lim._kmax):
        if d1 == 0.0 and d2 == 0.0:
            return (mx if mx >= -mn else -mn), peak, x, mn, mx
        d2 = lim._brake(d1, d2)
        d1 = d1 + d2
        x = x + d1
        if not (lo <= x <= hi and -vcap <= d1 <= vcap):
            return None
        if x > mx:
            mx = x
        elif x < mn:
            mn = x
        if d1 > peak or -d1 > peak:
            peak = d1 if d1 >= 0.0 else -d1
    return None


def iterated_rest(lim: MotionLimiter, y: float, y1: float, y2: float) -> float:
    for _ in range(lim._kmax):
        if y1 == 0.0 and y2 == 0.0:
            break
        y2 = lim._brake(y1, y2)
        y1 = y1 + y2
        y = y + y1
    return y


def same_floats(a: tuple[float, ...] | float | None, b: tuple[float, ...] | float | None) -> bool:
    """Equal as bits (the sign of a zero included)."""
    if a is None or b is None:
        return a is b
    ta = a if isinstance(a, tuple) else (a,)
    tb = b if isinstance(b, tuple) else (b,)
    return len(ta) == len(tb) and struct.pack(f"<{len(ta)}d", *ta) == struct.pack(f"<{len(tb)}d", *tb)


SPECIAL = st.sampled_from([0.0, -0.0, 1.0, -1.0, 0.5, -0.5])


@st.composite
def limits(draw: st.DrawFn) -> EnvelopeLimits:
    if draw(st.booleans()):
        return draw(st.sampled_from([EnvelopeLimits(), HORIZON_BOUND]))
    return EnvelopeLimits(
        rate_max_deg_s=draw(st.floats(1.0, 30.0)),
        accel_max_deg_s2=draw(st.floats(5.0, 300.0)),
        jerk_max_deg_s3=draw(st.floats(20.0, 3000.0)),
        frame_period_s=draw(st.sampled_from([0.001, 0.005, 0.01, 0.02, 0.05])),
    )


@settings(max_examples=examples(400), deadline=None)
@given(
    limits(),
    st.integers(0, 2),
    st.floats(-0.2, 0.2),
    st.one_of(st.floats(-1.2, 1.2), SPECIAL),
    st.one_of(st.floats(-1.1, 1.1), SPECIAL),
    st.sampled_from(["plain", "jerk", "small"]),
)
def test_the_braking_path_simulations_are_the_braking_law_stepped_frame_by_frame(
    lim_limits: EnvelopeLimits, axis: int, x: float, d1_frac: float, d2_frac: float, scale: str
) -> None:
    lim = MotionLimiter(lim_limits, GEOMETRY)
    # Rates as fractions of the cap, or of the jerk step and the terminal band (the terminal rule's edge).
    d1 = d1_frac * {"plain": lim._vcap[axis], "jerk": lim._j, "small": lim._small}[scale]
    d2 = d2_frac * (lim._a if scale == "plain" else lim._j)
    assert same_floats(lim._path(axis, x, d1, d2), iterated_path(lim, axis, x, d1, d2))
    assert same_floats(lim._rest_offset(x, d1, d2), iterated_rest(lim, x, d1, d2))


def test_a_braking_path_that_ends_exactly_at_the_horizon_is_judged_as_stepped() -> None:
    """The rates around the fastest one whose braking still ends at rest within the horizon,
    found by stepping B: there the terminal rule's last frames decide safe or not."""
    lim = MotionLimiter(HORIZON_BOUND, GEOMETRY)
    axis = 2
    lo, hi = 0.0, lim._vcap[axis]
    assert iterated_path(lim, axis, 0.0, lo, 0.0) is not None and iterated_path(lim, axis, 0.0, hi, 0.0) is None
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if not lo < mid < hi:
            break
        if iterated_path(lim, axis, 0.0, mid, 0.0) is None:
            hi = mid
        else:
            lo = mid
    rates = [lo, hi]
    for _ in range(20):
        rates += [math.nextafter(rates[-2], 0.0), math.nextafter(rates[-1], 1.0)]
    outcomes = set()
    for d1 in rates:
        for d2 in (0.0, lim._j, -lim._j):
            expected = iterated_path(lim, axis, 0.0, d1, d2)
            outcomes.add(expected is None)
            assert same_floats(lim._path(axis, 0.0, d1, d2), expected), (d1, d2)
    assert outcomes == {True, False}  # both sides of the horizon were reached

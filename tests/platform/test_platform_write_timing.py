"""When the core writes, and what the writes do in REAL time.

A fresh command goes to the serial line at once and writes are never closer together than the
envelope's frame period. The limits must hold against elapsed wall time: the written samples are
checked at their real stamps (the ``now_ns`` of the core step that emitted the bytes), whatever
the arrival pattern — jitter, bursts, gaps — and so are soft start and the two parks with their
own lower limits.
"""

from __future__ import annotations

import itertools
import math
import random
from collections.abc import Callable

from hypothesis import given, settings
from hypothesis import strategies as st

from drivesim.services.platform.core import (
    MAX_CLOCK_DRIFT_PPM,
    PHASE_LOOK_SLOTS,
    PHASE_MARGIN_NS,
    PHASE_STEP_NS,
    PHASE_WINDOW,
    Mode,
    SafetyConfig,
    phase_target_ns,
)
from drivesim.services.platform.envelope import EnvelopeLimits, EnvelopeRegion
from drivesim.services.platform.kinematics import SeatPose
from tests.platform.platform_sim import MS, Drive, real_time_violations

CFG = SafetyConfig(limits=EnvelopeLimits(frame_period_s=0.5 / 90))  # as the service sets it at 90 Hz
PERIOD_NS = round(CFG.limits.frame_period_s * 1e9)
TICK_NS = 5 * MS
REGION = EnvelopeRegion(CFG.limits, CFG.kinematics.geometry)
PoseFn = Callable[[int], tuple[float, float, float]]


def sway(now_ns: int) -> tuple[float, float, float]:
    t = now_ns / 1e9
    return (math.radians(2.0) * math.sin(1.3 * t), math.radians(3.0) * math.sin(0.7 * t), 0.0)


def test_at_90_hz_every_command_is_written_within_half_a_frame_of_its_arrival() -> None:
    # Two write slots per frame period: a command waits at most one slot (half a frame).
    arrivals = [round(k * 1e9 / 90) + 3_700_000 for k in range(1, 90 * 8)]
    d = Drive()
    d.arm(sway)
    d.run([d.now + a for a in arrivals], sway, d.now + 8000 * MS)
    last = [s for s in d.steps if s[0] >= d.now - 2000 * MS]
    assert all(s[2] is Mode.ACTIVE for s in last), "the core never became active"
    writes = [t for t, _cmd, _mode, wrote in last if wrote]
    came = [t for t, cmd, _mode, _wrote in last if cmd]
    assert len(came) > 150
    for a in came[:-1]:
        first = next(t for t in writes if t >= a)
        assert first - a <= PERIOD_NS + PHASE_STEP_NS, (first - a) / 1e6


@settings(max_examples=8, deadline=None)
@given(
    offset_ms=st.floats(0.0, 11.0),
    jitter_ms=st.floats(0.0, 4.5),
    drift_ppm=st.floats(-100.0, 100.0),
    seed=st.integers(0, 2**16),
)
def test_at_90_hz_the_grid_starts_just_after_the_arrivals_and_follows_their_drift(
    offset_ms: float, jitter_ms: float, drift_ppm: float, seed: int
) -> None:
    # Two slots per command: the grid's phase is set modulo one slot when frames start going
    # out, just after nearly all arrivals, so a command waits for its slot about the margin, not
    # up to half a frame; and it follows a stream whose clock runs apart from ours (another host).
    rng = random.Random(seed)

    def late_ns() -> int:
        return round((offset_ms + rng.uniform(0.0, jitter_ms)) * MS)

    d = Drive()
    d.arm(sway, late_ns)
    start = d.now
    period_ns = 1e9 / 90 * (1 + drift_ppm * 1e-6)
    d.run([start + round(k * period_ns) + late_ns() for k in range(1, 90 * 5)], sway, start + 5000 * MS)
    steps = [s for s in d.steps if s[0] >= start]
    writes = [t for t, _cmd, _mode, wrote in steps if wrote]
    came = [t for t, cmd, _mode, _wrote in steps if cmd]
    assert all(s[2] is Mode.ACTIVE for s in steps)
    waits = [next(t for t in writes if t >= a) - a for a in came[:-1]]
    # The margin, the window's own drift (its quantile leans on its oldest arrivals when the stream
    # runs fast), the most the drift estimate may carry the target forward (noise included: it is
    # capped at MAX_CLOCK_DRIFT_PPM over half the window), the steering's lag (PHASE_LOOK_SLOTS
    # between looks), the largest arrival past the quantile. A grid that lags a slow stream makes
    # its arrivals wait a whole slot (5.6 ms), far beyond this.
    window_drift_ns = abs(drift_ppm) * 1e-6 * PHASE_WINDOW * period_ns
    carry_ns = MAX_CLOCK_DRIFT_PPM * 1e-6 * (came[-1] - came[0]) / 2
    bound = (
        jitter_ms * MS + PHASE_MARGIN_NS + window_drift_ns + carry_ns + 2 * PHASE_LOOK_SLOTS * PHASE_STEP_NS + 50_000
    )
    assert max(waits) <= bound, f"waited up to {max(waits) / 1e6:.2f} ms (bound {bound / 1e6:.2f} ms)"


def phase_after(target_ns: int, anchor_ns: int, period_ns: int) -> int:
    """Where target_ns falls after anchor_ns, modulo one command period, in (-P/2, P/2]."""
    return ((target_ns - anchor_ns + period_ns // 2) % period_ns) - period_ns // 2


@settings(max_examples=30, deadline=None)
@given(
    jump_ms=st.floats(0.5, 5.0),
    at=st.floats(0.3, 0.7),
    jitter_ms=st.floats(0.0, 2.0),
    seed=st.integers(0, 2**16),
)
def test_a_jump_in_phase_is_not_taken_for_a_drift(jump_ms: float, at: float, jitter_ms: float, seed: int) -> None:
    # Another sender takes over part-way through the window, its frames later by jump_ms: the
    # grid's target must land just after the new stream (its jitter, the margin), carried forward
    # by no more than the clock drift a real pair of hosts could have over half the window. (The
    # difference of the halves' means read the whole jump as drift: a target late by it for 11 s.)
    rng = random.Random(seed)
    period_ns = 2 * PERIOD_NS
    jump_ns = round(jump_ms * MS)
    cut = round(at * PHASE_WINDOW)
    arrivals = [
        k * period_ns + (jump_ns if k >= cut else 0) + round(rng.uniform(0.0, jitter_ms) * MS)
        for k in range(PHASE_WINDOW)
    ]
    target = phase_target_ns(arrivals, PERIOD_NS)
    assert target is not None
    cap_ns = MAX_CLOCK_DRIFT_PPM * 1e-6 * (arrivals[-1] - arrivals[0]) / 2
    after_new = phase_after(target, (PHASE_WINDOW - 1) * period_ns + jump_ns, period_ns)
    assert after_new <= jitter_ms * MS + PHASE_MARGIN_NS + cap_ns + 1_000, after_new / 1e6
    # and still after (nearly) every arrival of the stream that sends now
    assert after_new >= PHASE_MARGIN_NS - 1_000, after_new / 1e6


def test_a_run_of_late_arrivals_does_not_carry_the_target_forward() -> None:
    # A hiccup of the sender's host: 40 arrivals in a row 4 ms late, in the newer half. Fewer than a
    # quarter of a half, so the drift estimate (interquartile means) ignores them; and more than the 1 %
    # the quantile leaves, so the target covers them, but by no more than their own lateness.
    period_ns = 2 * PERIOD_NS
    late = range(700, 740)
    arrivals = [k * period_ns + (4 * MS if k in late else 0) for k in range(PHASE_WINDOW)]
    target = phase_target_ns(arrivals, PERIOD_NS)
    assert target is not None
    assert phase_after(target, 0, period_ns) == 4 * MS + PHASE_MARGIN_NS


# -- arrival patterns and motions ----------------------------------------------------------------


@st.composite
def arrival_gaps_ms(draw: st.DrawFn) -> list[float]:
    """Gaps between command arrivals: 90 Hz with 0–20 ms jitter, bursts, gaps up to 90 ms."""
    gaps: list[float] = []
    jitter = draw(st.floats(0.0, 20.0))
    n = draw(st.integers(120, 300))
    while len(gaps) < n:
        kind = draw(st.sampled_from(["jitter"] * 6 + ["burst", "gap"]))
        if kind == "jitter":
            gaps.append(max(0.05, 1000 / 90 + draw(st.floats(-jitter / 2, jitter / 2))))
        elif kind == "burst":
            n = draw(st.integers(2, 5))
            gaps += [draw(st.floats(0.05, 1.0 / n)) for _ in range(n)]
        else:
            gaps.append(draw(st.floats(20.0, 90.0)))
    return gaps


@st.composite
def motions(draw: st.DrawFn) -> PoseFn:
    """Target motions that push every limit: large sinusoids, steps to the corners, reversals."""
    kind = draw(st.sampled_from(["sine", "corners", "reversal"]))
    if kind == "sine":
        amp = math.radians(draw(st.floats(3.0, 12.0)))
        hz = draw(st.floats(0.3, 3.0))

        def sine(now_ns: int) -> tuple[float, float, float]:
            w = 2 * math.pi * hz * now_ns / 1e9
            return (amp * math.sin(w), amp * math.cos(w), amp * math.sin(0.5 * w))

        return sine
    hold_ms = draw(st.integers(40, 400)) if kind == "corners" else draw(st.integers(60, 150))
    corners = draw(st.lists(st.tuples(*[st.sampled_from([-1.0, -0.5, 0.0, 0.5, 1.0])] * 3), min_size=2, max_size=6))

    def steps(now_ns: int) -> tuple[float, float, float]:
        c = corners[(now_ns // (hold_ms * MS)) % len(corners)]
        return (c[0], c[1], c[2])  # far outside: clamped to the envelope's corners and edges

    return steps


def ticks_with_jitter(start: int, end: int, jitter_ms: float, rnd: random.Random) -> list[int]:
    """The shell's own ticks: every 5 ms, late by up to jitter_ms (a loaded machine)."""
    out, t = [], start
    while t < end:
        t += TICK_NS + round(rnd.uniform(0.0, jitter_ms) * MS)
        out.append(t)
    return out


def worst(violations: list[tuple[str, int, int, float, float]]) -> str:
    by_kind: dict[str, tuple[float, float]] = {}
    for what, _axis, _k, value, cap in violations:
        if abs(value) > by_kind.get(what, (0.0, 0.0))[0]:
            by_kind[what] = (abs(value), cap)
    return ", ".join(f"{w}: {v:.4g} > {c:g}" for w, (v, c) in sorted(by_kind.items()))


@settings(max_examples=25, deadline=None)
@given(arrival_gaps_ms(), motions())
def test_the_limits_hold_in_real_time_for_any_arrival_pattern(gaps_ms: list[float], motion: PoseFn) -> None:
    d = Drive()
    d.arm(lambda _t: (0.0, 0.0, 0.0))
    start = len(d.plant.frames)
    arrivals = [d.now + round(ms * MS) for ms in itertools.accumulate(gaps_ms)]
    d.run(arrivals, motion, arrivals[-1] + 50 * MS)
    frames = d.plant.frames[start - 3 :]
    times = [t for t, _ in frames]
    # On the core's own grid: a frame period apart (its phase moves ≤ PHASE_STEP_NS a slot), or
    # whole periods where a slot was stepped but not written.
    for a, b in itertools.pairwise(times):
        slots = round((b - a) / PERIOD_NS)
        assert slots >= 1 and abs((b - a) - slots * PERIOD_NS) <= slots * PHASE_STEP_NS, (a, b)
    violations = real_time_violations(frames, CFG.limits, CFG.kinematics)
    assert not violations, worst(violations)


@settings(max_examples=10, deadline=None)
@given(shift_ms=st.floats(0.5, 5.0), motion=motions())
def test_while_the_grid_steers_to_a_new_phase_the_limits_hold_in_real_time(shift_ms: float, motion: PoseFn) -> None:
    # The stream's phase jumps later (a switch to a cueing instance on another host): the grid steers
    # towards it slot by slot while the seat moves at its limits. Each shortened or lengthened
    # slot changes the written motion in real time; the steps must stay too small to break a limit.
    d = Drive()
    d.arm(lambda _t: (0.0, 0.0, 0.0))
    start = d.now
    first = len(d.plant.frames)
    shift_ns = round(shift_ms * MS)
    # (A later phase is followed at once; an earlier one once the old has left the window.)
    d.run([start + round(k * 1e9 / 90) + shift_ns for k in range(1, 90 * 4)], motion, start + 4000 * MS)
    frames = d.plant.frames[first - 3 :]
    times = [t for t, _ in frames]
    steered = sum(1 for a, b in itertools.pairwise(times) if b - a != PERIOD_NS)
    assert steered > 50, f"the grid steered in only {steered} slots"
    violations = real_time_violations(frames, CFG.limits, CFG.kinematics)
    assert not violations, worst(violations)


# -- soft start and the parks, with their own lower limits -----------------------------------------


def mode_frames(d: Drive, mode: Mode, skip_s: float = 0.0) -> list[tuple[int, tuple[int, int, int]]]:
    frames = [f for f, m in zip(d.plant.frames, d.write_modes, strict=True) if m == (mode, mode)]
    return [f for f in frames if f[0] >= frames[0][0] + skip_s * 1e9] if frames else []


@settings(max_examples=6, deadline=None)
@given(
    st.floats(0.0, 20.0),
    st.floats(0.0, 4.0),
    st.tuples(*[st.sampled_from([-4.0, -2.0, 2.0, 4.0])] * 3),
    st.sampled_from(["disarm", "watchdog"]),
    st.integers(0, 2**31 - 1),
)
def test_soft_start_and_parks_hold_their_limits_in_real_time(
    jitter_ms: float, tick_jitter_ms: float, target_deg: tuple[float, float, float], park: str, seed: int
) -> None:
    target = REGION.clamp(SeatPose(*(math.radians(v) for v in target_deg)))
    rnd = random.Random(seed)

    def stream(start: int, end: int) -> list[int]:
        """90 Hz with 0..jitter_ms of jitter."""
        out, t = [], start
        while t < end:
            t += round((1000 / 90 + rnd.uniform(-jitter_ms / 2, jitter_ms / 2)) * MS)
            out.append(t)
        return out

    d = Drive()
    d.run(stream(0, 100 * MS), lambda _t: target, 100 * MS)
    assert d.safety.arm(d.now) is None
    # Soft start towards a tilted target (≥ 2° per axis away: several seconds at ≤ 3°/s).
    while d.safety.mode is not Mode.ACTIVE and d.now < 30_000 * MS:
        end = d.now + 1000 * MS
        d.run(stream(d.now, end), lambda _t: target, end, ticks_with_jitter(d.now, end, tick_jitter_ms, rnd))
    assert d.safety.mode is Mode.ACTIVE
    soft = mode_frames(d, Mode.SOFT_START)
    assert len(soft) > 100
    violations = real_time_violations(soft, CFG.limits, CFG.kinematics, rate_deg_s=3.0, accel_deg_s2=10.0)
    assert not violations, "soft start: " + worst(violations)
    end = d.now + 8000 * MS
    if park == "disarm":
        assert d.safety.disarm(d.now) is None
        more = stream(d.now, end)  # the stream goes on: a normal park, ≤ 3°/s
        rate, accel = 3.0, 10.0
    else:
        more = []  # the stream stops: the watchdog parks, ≤ 10°/s
        rate, accel = 10.0, 20.0
    d.run(more, lambda _t: target, end, ticks_with_jitter(d.now, end, tick_jitter_ms, rnd))
    assert d.safety.mode is Mode.PARKED
    parking = mode_frames(d, Mode.PARKING)
    assert len(parking) > 50
    violations = real_time_violations(parking, CFG.limits, CFG.kinematics, rate_deg_s=rate, accel_deg_s2=accel)
    assert not violations, f"{park} park: " + worst(violations)


def test_a_late_wake_up_keeps_the_write_grid() -> None:
    # The shell may wake late for a slot (a busy host). The grid stays where it was: the next
    # slots come on it (within the phase steering), and a slot missed entirely is stepped but not
    # written, so the written frames stay a subset of one uniform grid.
    d = Drive()
    d.arm(sway)
    core = d.safety
    slot = core.next_write_ns()
    assert slot is not None
    late = slot + 3 * MS
    d.step(late, None)
    following = core.next_write_ns()
    assert following is not None and abs(following - (slot + PERIOD_NS)) <= PHASE_STEP_NS
    very_late = following + 2 * PERIOD_NS + 1 * MS  # two whole slots missed
    sent = core.frames_sent
    d.step(very_late, None)
    assert core.frames_sent == sent + 1  # one write for three slots
    after = core.next_write_ns()
    assert after is not None and abs(after - (following + 3 * PERIOD_NS)) <= 2 * PHASE_STEP_NS

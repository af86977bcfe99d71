"""A periodic loop driven in lockstep, late by a given amount at every step, and what "no drift"
means for it: the check shared by the lockstep tests of every loop on a rate keeper (input's own
timer, the viewer's scene, the experiment's heartbeat).

The loop sleeps as the runtime's shell does (to the core's wake-up, never back in time), then
runs ``late`` ns after it. A tick on a drift-free grid of period T from ``start`` is run in every
period the loop ran in at all, once: a stall skips the periods it slept through instead of
making them up back to back, and lateness never moves the grid.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence

from hypothesis import strategies as st


def lateness(period_ns: int, stalls: bool) -> st.SearchStrategy[list[int]]:
    """How late each step runs: within its period, or (``stalls``) now and then whole periods late."""
    on_time = st.integers(0, period_ns - 1)
    step = st.one_of(on_time, on_time, on_time, st.integers(period_ns, 6 * period_ns)) if stalls else on_time
    return st.lists(step, min_size=1, max_size=300)


def drive(
    wake: Callable[[int], int | None], step: Callable[[int], bool], start_ns: int, late_ns: Sequence[int]
) -> tuple[list[int], list[int]]:
    """Step at each wake-up plus its lateness; (the times of every step, the times of the ticks)."""
    now, steps, ticks = start_ns, [], []
    for late in late_ns:
        due = wake(now)
        assert due is not None
        now = max(now, due) + late
        steps.append(now)
        if step(now):
            ticks.append(now)
    return steps, ticks


def assert_on_grid(start_ns: int, period_ns: int, steps: list[int], ticks: list[int]) -> None:
    """One tick in every period the loop ran in, none twice in a period (no burst after a stall)."""
    slots = [(t - start_ns) // period_ns for t in ticks]
    assert all(a < b for a, b in itertools.pairwise(slots)), f"two ticks in one period: {slots}"
    ran_in = sorted({(t - start_ns) // period_ns for t in steps})
    assert slots == ran_in, f"periods with a step but no tick: {sorted(set(ran_in) - set(slots))[:5]}"


def assert_n_ticks(start_ns: int, period_ns: int, steps: list[int], ticks: list[int]) -> None:
    """Over N periods, N ticks (±1), when no step was a whole period late."""
    periods = (steps[-1] - start_ns) // period_ns + 1
    assert abs(len(ticks) - periods) <= 1, (len(ticks), periods)

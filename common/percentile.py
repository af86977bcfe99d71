"""One percentile for every latency and rate figure drivesim reports (status, the viewer's skew,
the benchmarks) and the one place its index rules live.

The default rule is the nearest rank, the value at round(q/100 · (n − 1)) of the sorted values:
numpy's ``percentile(..., method="nearest")`` without numpy (the box by the seat installs none).
``rule="above"`` is the value at floor(q/100 · n), the smallest value with more than q % of the
values at or below it: it leans high, so the platform's write grid, steered to just after the
p99 of the commands' arrival phases (platform core, ``_phase_step``), waits for one more arrival
rather than one less. Either is always one of the values, so a p99 of frame counts is a frame
count.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Literal

Rule = Literal["nearest", "above"]


def rank(n: int, q: float, rule: Rule = "nearest") -> int:
    """The index into ``n`` sorted values (n ≥ 1) that the ``q``-th percentile takes under ``rule``."""
    if not 0.0 <= q <= 100.0:
        raise ValueError(f"percentile {q} is outside 0..100")
    if n < 1:
        raise ValueError("no values have no rank")
    if rule == "nearest":
        return round(q / 100 * (n - 1))
    if rule == "above":
        # Floor division of q·n by 100 (exact for whole q): the integer rule (99 * n) // 100,
        # never a float's 98.999… rounded down.
        return min(n - 1, int((q * n) // 100))
    raise ValueError(f"unknown percentile rule {rule!r}")


def percentile(values: Iterable[float], q: float, rule: Rule = "nearest") -> float:
    """The ``q``-th percentile (0–100) of ``values`` under ``rule``; NaN when there are none."""
    ordered = sorted(values)
    if not ordered:
        rank(1, q, rule)  # the same refusals as with values
        return float("nan")
    return ordered[rank(len(ordered), q, rule)]

"""The one percentile (common/percentile.py) is numpy's nearest-rank percentile."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivesim.common.percentile import percentile

VALUES = st.lists(st.floats(-1e9, 1e9, allow_nan=False), min_size=1, max_size=200)
QS = st.floats(0.0, 100.0)


@given(VALUES, QS)
def test_it_is_numpys_nearest_rank(values: list[float], q: float) -> None:
    assert percentile(values, q) == float(np.percentile(values, q, method="nearest"))


@given(VALUES, QS)
def test_it_is_one_of_the_values_and_does_not_care_about_order(values: list[float], q: float) -> None:
    assert percentile(values, q) in values
    assert percentile(reversed(values), q) == percentile(values, q)


def test_none_is_nan_and_a_q_outside_0_to_100_is_refused() -> None:
    assert math.isnan(percentile([], 50))
    with pytest.raises(ValueError, match="outside"):
        percentile([1.0], 101)


@given(VALUES, QS)
def test_the_above_rule_is_the_smallest_value_with_more_than_q_percent_at_or_below_it(
    values: list[float], q: float
) -> None:
    got = percentile(values, q, rule="above")
    ordered = sorted(values)
    n = len(ordered)
    # By definition, from the sorted values alone: the first position whose share at or below
    # exceeds q %, or the largest value when none does (q = 100).
    first = next((i for i in range(n) if (i + 1) * 100 > q * n), n - 1)
    assert got == ordered[first]


def test_the_above_rule_is_the_platform_grids_integer_rule_for_every_window() -> None:
    """The write grid's p99 (platform core, _phase_step) took index min(n-1, 99·n // 100)."""
    for n in range(1, 5001):
        ordered = list(range(n))
        assert percentile(ordered, 99, rule="above") == min(n - 1, (99 * n) // 100), n
    assert percentile([1, 2, 3, 4], 100, rule="above") == 4 and percentile([5, 6], 0, rule="above") == 5


def test_an_unknown_rule_is_refused() -> None:
    with pytest.raises(ValueError, match="rule"):
        percentile([1.0], 50, rule="middle")  # type: ignore[arg-type]

"""SSQ scoring against the published key and maxima, and hand-worked cases."""

from __future__ import annotations

import pytest

from drivesim.services.experiment import ssq


def test_the_key_has_seven_items_per_subscale_and_five_double_loadings() -> None:
    assert ssq.N_ITEMS == 16 and len(ssq.ITEMS) == 16
    subscales = (ssq.NAUSEA_ITEMS, ssq.OCULOMOTOR_ITEMS, ssq.DISORIENTATION_ITEMS)
    assert [len(s) for s in subscales] == [7, 7, 7]
    loads = {i: sum(i in s for s in subscales) for i in range(1, 17)}
    assert {i for i, n in loads.items() if n == 2} == {1, 5, 8, 9, 11}
    assert all(n >= 1 for n in loads.values())
    assert 8 in ssq.DISORIENTATION_ITEMS  # nausea counts in D (the published maximum needs it)


@pytest.mark.parametrize(
    ("rating", "expected"),
    [
        (0, (0.0, 0.0, 0.0, 0.0)),
        (1, (66.78, 53.06, 97.44, 78.54)),
        (3, (200.34, 159.18, 292.32, 235.62)),  # the published maxima
    ],
)
def test_uniform_answers_give_the_published_scores(rating: int, expected: tuple[float, ...]) -> None:
    s = ssq.score([rating] * 16)
    assert (s.nausea, s.oculomotor, s.disorientation, s.total) == expected


def test_hand_worked_cases() -> None:
    # Only "nausea" (item 8) moderate: N and D each get 2; TS counts it twice.
    s = ssq.score([0, 0, 0, 0, 0, 0, 0, 2, 0, 0, 0, 0, 0, 0, 0, 0])
    assert (s.raw_nausea, s.raw_oculomotor, s.raw_disorientation) == (2, 0, 2)
    assert (s.nausea, s.oculomotor, s.disorientation, s.total) == (19.08, 0.0, 27.84, 14.96)
    # Fatigue slight (O), eyestrain severe (O), vertigo slight (D), burping moderate (N).
    s = ssq.score([0, 1, 0, 3, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 0, 2])
    assert (s.raw_nausea, s.raw_oculomotor, s.raw_disorientation) == (2, 4, 1)
    assert (s.nausea, s.oculomotor, s.disorientation) == (19.08, 30.32, 13.92)
    assert s.total == 26.18  # 7 × 3.74
    # General discomfort slight: one step of N and of O, two steps of TS.
    s = ssq.score([1] + [0] * 15)
    assert (s.nausea, s.oculomotor, s.disorientation, s.total) == (9.54, 7.58, 0.0, 7.48)


@pytest.mark.parametrize("bad", [[0] * 15, [0] * 17, [4] + [0] * 15, [-1] + [0] * 15, [True] + [0] * 15])
def test_incomplete_or_out_of_range_answers_are_refused(bad: list[int]) -> None:
    with pytest.raises(ValueError):
        ssq.score(bad)


def test_operator_input_parses_digits_labels_and_unambiguous_prefixes() -> None:
    assert [ssq.parse_rating(t) for t in ("0", " 3 ", "none", "Slight", "m", "se", "n")] == [0, 3, 0, 1, 2, 3, 0]
    for bad in ("4", "-1", "s", "", "x", "1.5", "severely"):
        with pytest.raises(ValueError):
            ssq.parse_rating(bad)


def test_fms_range() -> None:
    assert ssq.check_fms(0) == 0 and ssq.check_fms(20) == 20
    for bad in (-1, 21, 2.5, True):
        with pytest.raises(ValueError):
            ssq.check_fms(bad)

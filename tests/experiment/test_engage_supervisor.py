"""The experiment service as the rig's supervisor (R13): its engaged heartbeat goes out ten times a
second on its own grid, at once when the answer changes, says engaged only while a session's step
wants the seat armed, and is put before the arm or disarm it comes with."""

from __future__ import annotations

import itertools
from pathlib import Path

from hypothesis import given, settings
from hypothesis import strategies as st

from drivesim.common.messages import EngagedHeartbeat
from drivesim.common.runtime import Inbox
from drivesim.services.experiment.engage import EngageBeacon
from drivesim.services.experiment.service import ExperimentParams, ExperimentService
from tests.support.grid import assert_n_ticks, assert_on_grid, drive, lateness

MS = 1_000_000
PERIOD = 100 * MS


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 40 * MS), st.booleans()), min_size=1, max_size=80))
def test_the_beacon_beats_on_its_grid_and_at_once_on_a_change(calls: list[tuple[int, bool]]) -> None:
    beacon = EngageBeacon(PERIOD)
    now, beats, said = 0, [], None
    for gap, engaged in calls:
        now += gap
        deadline = beacon.next_ns
        due = beacon.due(now, engaged)
        if engaged is not said:
            assert due, "a change must go out at once"
        elif deadline is not None and now < deadline:
            assert not due, "no extra beat before the grid's next point"
        else:
            assert due, "the grid's point has come"
        if due:
            beats.append((now, engaged))
            said = engaged
    # Called at least every 40 ms, it is never silent for more than a period and one call's gap.
    for (t0, _), (t1, _) in itertools.pairwise(beats):
        assert t1 - t0 <= PERIOD + 40 * MS, (t0, t1)


def _service(tmp_path: Path, participant: str = "P09") -> ExperimentService:
    params = ExperimentParams.from_mapping(
        {"participant": participant, "protocol": "study", "results_dir": str(tmp_path)}
    )
    return ExperimentService(params, "main")


def _heartbeats(out: list) -> list[EngagedHeartbeat]:
    return [m for name, m in out if name == "engaged"]


def test_ten_a_second_on_its_own_clock_and_engaged_only_in_an_armed_step(tmp_path: Path) -> None:
    svc = _service(tmp_path)
    beats = _heartbeats(svc.start(0))
    assert [b.engaged for b in beats] == [True] and beats[0].session == "P09-s1"
    now, wakes = 0, []
    while now < 2_000 * MS:
        now = max(now + MS, svc.next_wakeup_ns(now) or now + PERIOD)  # as the shell sleeps (never back)
        wakes.append(now)
        beats += _heartbeats(svc.step(now, Inbox()))
    assert len(beats) == 21, len(beats)  # at 0 and every 100 ms up to 2 s
    assert all(w % PERIOD == 0 for w in wakes if w <= 2_000 * MS), wakes[:5]
    assert all(b.engaged for b in beats)

    # Abort: "not engaged" goes out with the control's outputs, before the disarm is asked for.
    svc.take_calls()
    svc.control("abort", {"reason": "test"}, now + 5 * MS)
    out = svc.take_outputs()
    assert [b.engaged for b in _heartbeats(out)] == [False]
    assert ("platform", "disarm") in [(c.service, c.op) for c in svc.take_calls()]


def test_without_a_session_it_says_not_engaged(tmp_path: Path) -> None:
    svc = _service(tmp_path, participant="")
    beats = _heartbeats(svc.start(0))
    assert [(b.engaged, b.why) for b in beats] == [(False, "no session")]


def _beats(late_ns: list[int]) -> tuple[list[int], list[int]]:
    beacon = EngageBeacon(PERIOD)
    assert beacon.due(0, True)  # the first beat starts the grid

    def beat(now: int) -> bool:
        return beacon.due(now, True)

    steps, ticks = drive(lambda _now: beacon.next_ns, beat, 0, late_ns)
    return [0, *steps], [0, *ticks]


@settings(max_examples=60, deadline=None)
@given(lateness(PERIOD, stalls=False))
def test_the_heartbeat_keeps_its_grid_when_steps_come_late(late_ns: list[int]) -> None:
    steps, beats = _beats(late_ns)
    assert_on_grid(0, PERIOD, steps, beats)
    assert_n_ticks(0, PERIOD, steps, beats)


@settings(max_examples=60, deadline=None)
@given(lateness(PERIOD, stalls=True))
def test_after_a_stall_the_heartbeat_skips_what_it_missed_and_keeps_its_grid(late_ns: list[int]) -> None:
    steps, beats = _beats(late_ns)
    assert_on_grid(0, PERIOD, steps, beats)

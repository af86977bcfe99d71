"""Input's own timer (for when no vehicle_state arrives) keeps its grid, in lockstep: late steps
never move it, a stall skips the ticks it slept through instead of running them back to back."""

from __future__ import annotations

from hypothesis import given, settings

from drivesim.common.runtime import Inbox
from drivesim.services.input.service import InputParams, InputService
from tests.support.grid import assert_n_ticks, assert_on_grid, drive, lateness

RATE_HZ = 200.0
PERIOD_NS = round(1e9 / RATE_HZ)
START_NS = 1_234_567


def _run(late_ns: list[int]) -> tuple[list[int], list[int]]:
    core = InputService(InputParams.from_mapping({"rate_hz": RATE_HZ}))
    core.start(START_NS)

    def ticked(now: int) -> bool:
        return any(name == "controls" for name, _ in core.step(now, Inbox()))

    return drive(core.next_wakeup_ns, ticked, START_NS, late_ns)


@settings(max_examples=60, deadline=None)
@given(lateness(PERIOD_NS, stalls=False))
def test_late_steps_do_not_move_the_grid(late_ns: list[int]) -> None:
    steps, ticks = _run(late_ns)
    assert_on_grid(START_NS, PERIOD_NS, steps, ticks)
    assert_n_ticks(START_NS, PERIOD_NS, steps, ticks)


@settings(max_examples=60, deadline=None)
@given(lateness(PERIOD_NS, stalls=True))
def test_a_stall_skips_ticks_and_never_runs_one_twice(late_ns: list[int]) -> None:
    steps, ticks = _run(late_ns)
    assert_on_grid(START_NS, PERIOD_NS, steps, ticks)

"""The rate keeper keeps an absolute schedule and counts what it misses."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from drivesim.common.clock import ManualClock, RateKeeper


def test_no_drift_over_many_frames() -> None:
    clock = ManualClock()
    rk = RateKeeper(90.0, clock)
    first = rk.wait()
    for _ in range(9000):
        tick = rk.wait()
        clock.advance(1_234)  # work inside the frame must not push the schedule
    assert tick.index == 9000
    assert tick.deadline_ns == first.deadline_ns + 9000 * rk.period_ns
    assert rk.missed_total == 0


def test_a_stall_skips_and_counts_frames_instead_of_bursting() -> None:
    clock = ManualClock()
    rk = RateKeeper(100.0, clock)  # 10 ms
    rk.wait()
    clock.advance(35_000_000)  # stalled until 35 ms: frames 1 (10 ms) and 2 (20 ms) are lost
    tick = rk.wait()
    assert tick.missed == 2 and tick.index == 3
    assert tick.late_ns == 5_000_000  # frame 3 was due at 30 ms
    nxt = rk.wait()
    assert nxt.index == 4 and nxt.late_ns == 0 and nxt.missed == 0
    assert rk.missed_total == 2


@settings(max_examples=200, deadline=None)
@given(st.floats(30, 1000), st.lists(st.integers(0, 50_000_000), min_size=1, max_size=50))
def test_frames_are_never_run_early_and_indices_only_grow(rate: float, stalls: list[int]) -> None:
    clock = ManualClock()
    rk = RateKeeper(rate, clock)
    last = -1
    for stall in stalls:
        tick = rk.wait()
        assert tick.started_ns >= tick.deadline_ns
        assert tick.late_ns < rk.period_ns  # a frame more than one period late is skipped
        assert tick.index > last
        last = tick.index
        clock.advance(stall)


def test_timer_slack_is_tightened_for_the_thread_and_the_threads_it_starts() -> None:
    import ctypes
    import threading

    from drivesim.common.clock import tighten_timer_slack

    pr_get_timerslack = 30
    libc = ctypes.CDLL(None, use_errno=True)
    seen: list[int] = []

    def child() -> None:
        seen.append(libc.prctl(pr_get_timerslack, 0, 0, 0, 0))

    result: list[int] = []

    def run() -> None:  # on a thread of its own, so the test process's main thread keeps its slack
        assert tighten_timer_slack()
        result.append(libc.prctl(pr_get_timerslack, 0, 0, 0, 0))
        t = threading.Thread(target=child)
        t.start()
        t.join()

    t = threading.Thread(target=run)
    t.start()
    t.join()
    assert result == [1] and seen == [1]

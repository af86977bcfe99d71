"""The registry's rate next to the measured one (runtime.topic_rates, status detail["rates"]), and
what `drivesim status` shows of it: a real core stepped on a manual clock, its outputs marked on
rate meters as the shell's publishers mark them; no bus, no sleeps."""

from __future__ import annotations

from typing import Any

from hypothesis import example, given, settings
from hypothesis import strategies as st

from drivesim.common.bus import RateMeter
from drivesim.common.clock import ManualClock
from drivesim.common.runtime import Inbox, topic_rates
from drivesim.common.topics import FRAME_RATE_HZ, rate_window_ns, topic
from drivesim.services.cli import rates_off
from drivesim.services.physics.service import PhysicsParams, PhysicsService

S = 1_000_000_000


def _physics_rates(rate_hz: float, run_s: float) -> dict[str, dict[str, Any]]:
    """Physics run for ``run_s`` at ``rate_hz`` as its shell would run it; the rates its status gives."""
    clock = ManualClock()
    core = PhysicsService(PhysicsParams(rate_hz=rate_hz), "main")
    core.clock = clock
    meters = {name: RateMeter() for name in core.outputs()}
    core.start(clock.now_ns())
    while clock.now_ns() < run_s * S:
        wake = core.next_wakeup_ns(clock.now_ns())
        assert wake is not None
        clock.sleep_until(wake)
        for name, _msg in core.step(clock.now_ns(), Inbox()):
            meters[name].mark(clock.now_ns())
    published = [(topic(out.topic), topic(out.topic).key, meters[name]) for name, out in core.outputs().items()]
    return topic_rates(published, clock.now_ns(), running_for_ns=clock.now_ns())


def test_a_frame_clock_at_the_registrys_rate_is_not_off_and_at_half_of_it_is() -> None:
    on_rate = _physics_rates(FRAME_RATE_HZ, 3.0)
    state = on_rate["physics/state"]
    assert state["declared_hz"] == topic("vehicle_state").rate_hz == FRAME_RATE_HZ
    assert abs(state["measured_hz"] - FRAME_RATE_HZ) < 1.0 and state["off"] is False
    assert on_rate["physics/events"]["declared_hz"] is None and "off" not in on_rate["physics/events"]
    half = _physics_rates(FRAME_RATE_HZ / 2, 3.0)["physics/state"]
    assert abs(half["measured_hz"] - FRAME_RATE_HZ / 2) < 1.0 and half["off"] is True
    assert rates_off({"rates": {"physics/state": half}}) == [
        f"physics/state: {half['measured_hz']:g} Hz measured, {FRAME_RATE_HZ:g} Hz in the registry"
    ]
    assert rates_off({"rates": on_rate}) == [] and rates_off({}) == []


def test_nothing_is_judged_before_a_whole_window_has_been_measured() -> None:
    early = _physics_rates(FRAME_RATE_HZ / 2, rate_window_ns(topic("vehicle_state")) / S / 2)
    assert "off" not in early["physics/state"] and early["physics/state"]["measured_hz"] > 0


@settings(max_examples=100, deadline=None)
@given(
    st.lists(st.integers(0, 300_000_000), min_size=8, max_size=30),
    st.lists(st.integers(1, 900_000_000), max_size=5),
)
@example([0] * 7 + [300_000_000], [])  # the window's first message on time, its last 0.3 s late
def test_a_slow_key_that_also_goes_out_on_a_change_is_off_only_when_short(late: list[int], changes: list[int]) -> None:
    """experiment/state: 1 Hz, each up to 0.3 s late, and at once on a change."""
    t = topic("experiment_state")
    assert t.rate_hz == 1.0 and t.also_on_change
    meter = RateMeter()
    times = sorted([k * S + d for k, d in enumerate(late)] + [k * S + c for k, c in enumerate(changes)])
    for when in times:
        meter.mark(when)
    now = len(late) * S
    entry = topic_rates([(t, t.key, meter)], now, running_for_ns=now)[t.key]
    assert entry["off"] is False, (entry, times)
    silent = topic_rates([(t, t.key, RateMeter())], now, running_for_ns=now)[t.key]
    assert silent["measured_hz"] == 0.0 and silent["off"] is True

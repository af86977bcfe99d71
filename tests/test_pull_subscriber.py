"""Pull subscribers: samples wait in Zenoh's ring buffer and are decoded only when taken.

The viewer reads 90–1000 Hz state at 30 Hz this way, so no frame wakes its Python. A real
router and sessions; a callback subscriber on the same key tells when the samples have arrived.
"""

from __future__ import annotations

import time
import typing

import pytest

from drivesim.common.bus import Bus
from drivesim.common.clock import SystemClock
from drivesim.common.config import Params
from drivesim.common.messages import (
    ControlRequest,
    Message,
    PhysicsEvent,
    PhysicsEventKind,
    PlatformEvent,
    PlatformMode,
)
from drivesim.common.runtime import Core, Inbox, Input, ServiceShell, wait_until
from tests.conftest import Rig
from tests.support.shells import running


def event(n: int) -> PlatformEvent:
    return PlatformEvent(from_mode=PlatformMode.SILENT, to_mode=PlatformMode.SILENT, reason="test", detail=str(n))


def test_nothing_is_decoded_on_arrival_and_a_take_gets_the_newest(rig: Rig) -> None:
    with rig.client() as bus:
        witness = bus.subscriber("platform_events", "queue")
        pulled = bus.subscriber("platform_events", "latest", pull=True)
        pub = bus.publisher("platform_events")
        for n in range(50):
            pub.put(event(n))
        assert wait_until(lambda: witness.received >= 50, 10.0), witness.received
        assert pulled.received == 0 and pulled.rejected == 0  # nothing ran for the 50 arrivals
        got = pulled.take_latest()
        assert got is not None and got.msg.detail == "49"
        assert pulled.received == 1
        assert pulled.take_latest() is None  # taken: nothing new since
        pub.put(event(50))
        assert pulled.wait(10.0)
        newest = pulled.latest()
        assert newest is not None and newest.msg.detail == "50"


def test_a_pull_queue_keeps_every_message_in_order(rig: Rig) -> None:
    with rig.client() as bus:
        witness = bus.subscriber("platform_events", "queue")
        pulled = bus.subscriber("platform_events", "queue", pull=True, maxlen=64)
        pub = bus.publisher("platform_events")
        for n in range(30):
            pub.put(event(n))
        assert wait_until(lambda: witness.received >= 30, 10.0), witness.received
        assert [item.msg.detail for item in pulled.drain()] == [str(n) for n in range(30)]
        assert pulled.drain() == []


def test_a_stamped_pull_queue_carries_each_arrival_time_not_the_take(rig: Rig) -> None:
    # The platform's write grid follows the commands' arrivals while its loop takes them later.
    with rig.client() as bus:
        witness = bus.subscriber("platform_events", "queue")
        pulled = bus.subscriber("platform_events", "queue", pull=True, stamp_arrival=True, maxlen=64)
        pub = bus.publisher("platform_events")
        for n in range(10):
            pub.put(event(n))
        assert wait_until(lambda: witness.received >= 10, 10.0), witness.received
        assert pulled.received == 0 and pulled.rejected == 0  # stamped, not decoded
        arrived = {item.msg.detail: item.recv_ns for item in witness.drain()}
        taken_after_ns = time.monotonic_ns()
        items = pulled.drain()
        assert [item.msg.detail for item in items] == [str(n) for n in range(10)]
        for item in items:
            # Stamped on arrival (within the two callbacks' spread): a take's stamp would come
            # after taken_after_ns.
            assert item.recv_ns < taken_after_ns
            assert abs(item.recv_ns - arrived[item.msg.detail]) < 50_000_000
        with pytest.raises(ValueError, match="stamp_arrival"):
            bus.subscriber("platform_events", "queue", stamp_arrival=True)


def test_a_bad_payload_is_counted_when_taken_and_never_raised(rig: Rig) -> None:
    with rig.client() as bus:
        arrived: list[int] = []
        bus.subscribe_raw(bus.key("platform_events"), lambda _s: arrived.append(1))
        pulled = bus.subscriber("platform_events", "latest", pull=True)
        bus.session.put(bus.key("platform_events"), b"\xc1 not msgpack")
        assert wait_until(lambda: len(arrived) >= 1, 10.0)
        assert pulled.take_latest() is None
        assert pulled.rejected == 1 and pulled.last_error


def test_pull_runs_nothing_on_arrival_so_it_cannot_trigger_or_call_back(rig: Rig) -> None:
    with pytest.raises(ValueError, match="cannot trigger"):
        Input("vehicle_state", trigger=True, pull=True)
    with rig.client() as bus, pytest.raises(ValueError, match="no on_message"):
        bus.subscriber("platform_events", "latest", pull=True, on_message=lambda _item: None)


class LooksWhenAsked(Core):
    """Steps on every physics event but looks at its pull input only in a control operation."""

    service = "looker"

    def __init__(self, params: Params) -> None:
        super().__init__(params)
        self.steps = 0
        self._inbox: Inbox | None = None

    def inputs(self) -> dict[str, Input]:
        return {
            "tick": Input("physics_events", mode="queue", trigger=True),
            "seat": Input("platform_events", mode="latest", pull=True),
        }

    def step(self, now_ns: int, inbox: Inbox) -> list[tuple[str, Message]]:
        self.steps += 1
        self._inbox = inbox
        return []

    def control(self, op: str, args: dict[str, typing.Any], now_ns: int) -> dict[str, typing.Any]:
        assert self._inbox is not None
        item = self._inbox.latest("seat")
        return {"detail": item.msg.detail if item is not None else None}


def test_the_shell_takes_a_pull_input_only_when_the_core_looks_at_it(rig: Rig) -> None:
    core = LooksWhenAsked(Params())
    with (
        Bus.open(rig.cfg, "peer") as service_bus,
        rig.client() as bus,
        running(ServiceShell(core, service_bus, SystemClock())) as shell,
    ):
        witness = bus.subscriber("platform_events", "queue")
        seat, ticks = bus.publisher("platform_events"), bus.publisher("physics_events")
        tick = PhysicsEvent(kind=PhysicsEventKind.LAP, sim_time=0.0, lap=1)
        for n in range(20):
            seat.put(event(n))
            ticks.put(tick)
        assert wait_until(lambda: witness.received >= 20 and core.steps >= 20, 10.0), (witness.received, core.steps)
        pulled = shell._subs["seat"]
        assert pulled.received == 0  # twenty steps, and the input was never decoded
        reply = bus.query("control", ControlRequest(op="look"), service="looker", instance="main").replies
        assert reply and reply[0][1].ok and reply[0][1].result == {"detail": "19"}
        assert pulled.received == 1  # only the newest, once, when the core looked

"""How a service's shell puts its parameters: the starting ones reach a recorder that subscribes
after the service started (the box's platform before the PC's recorder; or a subscription that
reached the service late on a loaded host), and no parameter put ever holds the loop (the
platform's runs the watchdog). A real router, shells in this process, the test as the late
recorder and as the operator."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

import pytest

from drivesim.common.bus import Bus, Publisher
from drivesim.common.clock import SystemClock
from drivesim.common.config import Params, param
from drivesim.common.messages import ControlRequest, Message, ParamChange
from drivesim.common.runtime import Core, Inbox, ServiceShell, wait_until

from .conftest import Rig
from .support.shells import running

pytestmark = pytest.mark.slow


class Idle(Core):
    service = "idle"
    params_type = Params


def test_the_starting_parameters_reach_a_subscriber_that_comes_after_the_start(rig: Rig) -> None:
    # Once running, its starting parameters have gone out, to nobody.
    with (
        Bus.open(rig.cfg, "peer") as service_bus,
        Bus.open(rig.cfg, "peer") as late_bus,
        running(ServiceShell(Idle(Params()), service_bus, SystemClock())),
    ):
        late = late_bus.subscriber("params", "queue", service="idle", instance="main")
        heard: list[ParamChange] = []

        def said() -> bool:
            heard.extend(item.msg for item in late.drain())
            return bool(heard)

        assert wait_until(said, 10.0), "the starting parameters never reached the late subscriber"
        assert heard[0].source == "config" and heard[0].params == Params().as_dict()
        # Once: a later look finds no repeat (the loop wakes at least every 100 ms).
        assert not wait_until(lambda: said() and len(heard) > 1, 0.5), heard
        late.close()


@dataclass
class TickerParams(Params):
    gain: float = param(1.0, "a live parameter to change")


class Ticker(Core):
    """Steps every 10 ms, counting its steps."""

    service = "ticker"
    params_type = TickerParams

    def __init__(self, params: Params, instance: str = "main") -> None:
        super().__init__(params, instance)
        self.steps = 0
        self._next = 0

    def next_wakeup_ns(self, now_ns: int) -> int | None:
        return self._next

    def step(self, now_ns: int, inbox: Inbox) -> list[tuple[str, Message]]:
        self.steps += 1
        self._next = now_ns + 10_000_000
        return []


def test_a_parameter_put_that_blocks_never_holds_the_loop(rig: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
    """The params key is BLOCK: on a congested or cut link its put waits. Here every params put
    waits until the test ends; a params.set must still be answered and the loop keep stepping."""
    link_free = threading.Event()
    send = Publisher.send

    def congested(self: Publisher[Any], msg: Any) -> None:
        if self.topic.name == "params":
            link_free.wait(30.0)
        send(self, msg)

    monkeypatch.setattr(Publisher, "send", congested)
    core = Ticker(TickerParams())
    with Bus.open(rig.cfg, "peer") as service_bus, Bus.open(rig.cfg, "peer") as operator:
        try:
            with running(ServiceShell(core, service_bus, SystemClock())):
                reply = operator.query(
                    "control", ControlRequest(op="params.set", args={"gain": 2.0}), service="ticker", instance="main"
                ).replies
                assert reply and reply[0][1].ok, reply  # answered, though its put is still waiting
                before = core.steps
                assert wait_until(lambda: core.steps >= before + 20, 5.0), "the loop stopped stepping"
                link_free.set()  # the link frees before the shell stops: its stop flushes what waits
        finally:
            link_free.set()

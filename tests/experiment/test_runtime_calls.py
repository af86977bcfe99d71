"""The runtime's asynchronous control calls (Core.take_calls -> Inbox.call_results), on a real router.

Two shells run in this process on their own sessions: a callee with a control operation and a
caller that asks it (and an absent service) for things while it keeps stepping on its own clock.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import pytest

from drivesim.common.bus import Bus
from drivesim.common.clock import SystemClock
from drivesim.common.config import Params
from drivesim.common.messages import Message
from drivesim.common.runtime import Call, CallResult, ControlError, Core, Inbox, ServiceShell, wait_until

from ..conftest import Rig

pytestmark = pytest.mark.slow

STEP_NS = 10_000_000


class Callee(Core):
    service = "callee"
    params_type = Params

    def __init__(self, params: Params, instance: str = "main") -> None:
        super().__init__(params, instance)
        self.ops: list[str] = []

    def control(self, op: str, args: dict[str, Any], now_ns: int) -> dict[str, Any]:
        self.ops.append(op)
        if op == "echo":
            return {"echo": args}
        if op == "slow":
            time.sleep(0.5)  # a service that takes its time to answer
            return {}
        raise ControlError(f"callee refuses {op!r}")


class Caller(Core):
    """Asks for calls at start and at stop; records which step each result arrived in."""

    service = "caller"
    params_type = Params

    def __init__(self, params: Params, instance: str = "main") -> None:
        super().__init__(params, instance)
        self.steps = 0
        self.results: list[tuple[int, CallResult]] = []
        self._calls: list[Call] = []
        self._next = 0

    def start(self, now_ns: int) -> list[tuple[str, Message]]:
        self._calls = [
            Call("nobody", "echo", {}, timeout_s=1.0, tag="absent"),
            Call("callee", "slow", tag="slow"),
            Call("callee", "echo", {"n": 1}, tag="first"),
            Call("callee", "explode", tag="refused"),
        ]
        self._next = now_ns
        return []

    def next_wakeup_ns(self, now_ns: int) -> int | None:
        return self._next

    def step(self, now_ns: int, inbox: Inbox) -> list[tuple[str, Message]]:
        self.steps += 1
        self._next = now_ns + STEP_NS
        self.results.extend((self.steps, r) for r in inbox.call_results())
        return []

    def stop(self, now_ns: int) -> list[tuple[str, Message]]:
        self._calls = [Call("callee", "echo", {"bye": True}, tag="at stop")]
        return []

    def take_calls(self) -> list[Call]:
        calls, self._calls = self._calls, []
        return calls


def test_calls_run_in_order_off_the_step_thread_and_come_back_in_the_inbox(rig: Rig) -> None:
    callee, caller = Callee(Params()), Caller(Params())
    with Bus.open(rig.cfg, "peer") as callee_bus, Bus.open(rig.cfg, "peer") as caller_bus:
        callee_shell = ServiceShell(callee, callee_bus, SystemClock())
        caller_shell = ServiceShell(caller, caller_bus, SystemClock())
        ready = threading.Event()
        threads = [
            threading.Thread(target=callee_shell.run, kwargs={"ready": ready.set}),
            threading.Thread(target=caller_shell.run),
        ]
        threads[0].start()
        assert ready.wait(10.0)
        assert wait_until(lambda: ("callee", "main") in caller_bus.alive(0.5), 10.0)
        threads[1].start()
        try:
            assert wait_until(lambda: len(caller.results) == 4, 10.0), caller.results
        finally:
            caller_shell.request_stop()
            threads[1].join(10.0)
            callee_ops_at_stop = list(callee.ops)
            callee_shell.request_stop()
            threads[0].join(10.0)

    by_tag = {r.call.tag: (step, r) for step, r in caller.results}
    assert [r.call.tag for _, r in caller.results] == ["absent", "slow", "first", "refused"]  # in call order
    step_absent, absent = by_tag["absent"]
    assert not absent.ok and not absent.answered and "no answer" in absent.error
    # The slow service took half a second to answer, yet the core kept stepping every 10 ms.
    step_slow, slow = by_tag["slow"]
    assert slow.ok and step_slow - step_absent > 20
    _, first = by_tag["first"]
    assert first.ok and first.answered and first.result == {"echo": {"n": 1}}
    _, refused = by_tag["refused"]
    assert refused.answered and not refused.ok and "refuses 'explode'" in refused.error
    # A call asked for in stop() is still made before the shell returns.
    assert callee_ops_at_stop == ["slow", "echo", "explode", "echo"]

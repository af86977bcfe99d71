"""A service's starting parameters reach a recorder that subscribes after the service started (the
box's platform before the PC's recorder; or a subscription that reached the service late on a
loaded host): the shell says them once more when the first subscriber appears. A real router,
a shell in this process, and the test's own subscription as the late recorder."""

from __future__ import annotations

import threading

import pytest

from drivesim.common.bus import Bus
from drivesim.common.clock import SystemClock
from drivesim.common.config import Params
from drivesim.common.messages import ParamChange
from drivesim.common.runtime import Core, ServiceShell, wait_until

from .conftest import Rig

pytestmark = pytest.mark.slow


class Idle(Core):
    service = "idle"
    params_type = Params


def test_the_starting_parameters_reach_a_subscriber_that_comes_after_the_start(rig: Rig) -> None:
    with Bus.open(rig.cfg, "peer") as service_bus, Bus.open(rig.cfg, "peer") as late_bus:
        shell = ServiceShell(Idle(Params()), service_bus, SystemClock())
        ready = threading.Event()
        thread = threading.Thread(target=shell.run, kwargs={"ready": ready.set})
        thread.start()
        try:
            assert ready.wait(10.0)  # running: its starting parameters went out, to nobody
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
        finally:
            shell.request_stop()
            thread.join(10.0)

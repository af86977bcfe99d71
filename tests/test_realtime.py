"""Real-time scheduling of the frame-path services: applied to every thread of the process."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from drivesim.common.runtime import wait_until

from .conftest import Rig

PERMITTED = os.geteuid() == 0  # root here; elsewhere the refusal path is what runs
FIFO = os.SCHED_FIFO

PROBE = """
import json, os, threading, time
from drivesim.common.clock import use_realtime_priority
ready, done = threading.Event(), threading.Event()
before = {}
def running_before():  # a thread already running, as Zenoh's receive threads are
    before["tid"] = threading.get_native_id(); ready.set(); done.wait()
threading.Thread(target=running_before, daemon=True).start(); ready.wait()
why = use_realtime_priority(7)
before["prio"] = os.sched_getparam(before["tid"]).sched_priority
done.set()
seen = {}
t = threading.Thread(target=lambda: seen.update(thread=os.sched_getscheduler(0)))
t.start(); t.join()
print(json.dumps({"why": why, "main": os.sched_getscheduler(0), "prio": os.sched_getparam(0).sched_priority,
                  "thread": seen["thread"], "before": before["prio"],
                  "too_high": use_realtime_priority(10_000)}))
"""


def test_a_process_that_asks_runs_fifo_its_other_threads_one_below() -> None:
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=30, check=True)
    got = json.loads(out.stdout)
    assert "refused by the system" in got["too_high"]  # an impossible priority is refused, with the reason
    if PERMITTED:
        assert got["why"] == ""
        assert got["main"] == FIFO and got["prio"] == 7
        assert got["thread"] == FIFO  # a thread started afterwards
        # Threads already running (Zenoh's, decoding whatever arrives) one below the caller's loop:
        # untrusted input cannot keep the loop (the platform's watchdog) from running.
        assert got["before"] == 6
    else:
        assert "not permitted" in got["why"]
        assert got["main"] == os.SCHED_OTHER


def _policies(pid: int) -> dict[str, set[int]]:
    """Scheduling policy -> names of the process's threads under it."""
    out: dict[str, set[int]] = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{tid}/comm") as f:
            out.setdefault(f.read().strip(), set()).add(os.sched_getscheduler(int(tid)))
    return out


@pytest.mark.slow
@pytest.mark.skipif(not PERMITTED, reason="real-time scheduling needs root or an rtprio limit on this machine")
def test_drivesim_run_puts_every_thread_of_a_frame_path_service_on_fifo_unless_told_not_to(rig: Rig) -> None:
    fifo = rig.drivesim("run", "cueing", "--instance", "fifo")
    normal = rig.drivesim("run", "cueing", "--instance", "normal", "--no-realtime")
    with rig.client() as bus:
        assert wait_until(lambda: {("cueing", "fifo"), ("cueing", "normal")} <= set(bus.alive(0.5)), 20.0)
    assert len(os.listdir(f"/proc/{fifo.pid}/task")) > 3  # Zenoh's threads are there

    def all_under(pid: int, policy: int) -> bool:
        return {p for ps in _policies(pid).values() for p in ps} == {policy}

    # Once started (its token is up a moment before), every thread is moved.
    assert wait_until(lambda: all_under(fifo.pid, FIFO), 10.0), _policies(fifo.pid)
    assert all_under(normal.pid, os.SCHED_OTHER), _policies(normal.pid)

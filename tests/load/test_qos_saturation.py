"""R21: setpoint latency beside a saturating BLOCK publisher (tests/load/qos_load.py).

Router, a setpoint publisher at the frame rate with the registry's setpoint QoS, and a bulk
publisher putting 64 KiB payloads with congestion BLOCK as fast as it can, each its own process;
this test's session subscribes to both, as a box receiving setpoints and bulk over one link. Three
runs: setpoints alone (the floor), the bulk on another priority (DATA_LOW: R21 asks p99 ≤ 20 ms),
and the bulk on the setpoints' own priority (INTERACTIVE_HIGH, where drivesim's input and
controls also block: the deliberate deviation from R21, measured and printed, not asserted).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from drivesim.common.percentile import percentile
from tests.conftest import Rig, child_env
from tests.load.qos_load import BULK_KEY, SETPOINT_KEY, STAMP, key

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not os.environ.get("DRIVESIM_TIMING_ACCEPTANCE"),
        reason="timing acceptance run (latency): run with DRIVESIM_TIMING_ACCEPTANCE=1 on a quiet machine",
    ),
]

RUN_S = 10.0
P99_LIMIT_MS = 20.0
RUNS = (("alone", None), ("bulk on DATA_LOW", "DATA_LOW"), ("bulk on INTERACTIVE_HIGH", "INTERACTIVE_HIGH"))


class Watcher:
    def __init__(self, rig: Rig) -> None:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps("client"))
        conf.insert_json5("connect/endpoints", json.dumps([rig.router]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.lock = threading.Lock()
        self.latency_ms: list[float] = []
        self.bulk = 0
        self.subs = [
            self.session.declare_subscriber(key(rig.name, SETPOINT_KEY), self._setpoint),
            self.session.declare_subscriber(key(rig.name, BULK_KEY), self._bulk),
        ]

    def _setpoint(self, sample: zenoh.Sample) -> None:
        now = time.time_ns()
        (sent,) = STAMP.unpack_from(sample.payload.to_bytes())
        with self.lock:
            self.latency_ms.append((now - sent) / 1e6)

    def _bulk(self, _sample: zenoh.Sample) -> None:
        self.bulk += 1

    def take(self) -> tuple[list[float], int]:
        with self.lock:
            got, self.latency_ms = self.latency_ms, []
        bulk, self.bulk = self.bulk, 0
        return got, bulk

    def close(self) -> None:
        self.session.close()


def load(rig: Rig, role: str, *extra: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.load.qos_load", role, "--router", rig.router, "--rig", rig.name, *extra],
        env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    rig.procs.append(proc)  # type: ignore[arg-type]  # ended with the rig if the test fails
    return proc


def run_once(rig: Rig, watcher: Watcher, priority: str | None) -> dict[str, float]:
    bulk = load(rig, "saturate", "--priority", priority, "--seconds", str(RUN_S + 4)) if priority else None
    if bulk is not None:
        time.sleep(2.0)  # the bulk first fills the link; then the setpoints are measured in it
    watcher.take()
    setpoints = load(rig, "setpoints", "--seconds", str(RUN_S))
    out, err = setpoints.communicate(timeout=RUN_S + 30)
    assert setpoints.returncode == 0, err
    deadline = time.monotonic() + 2.0
    sent = int(out.split()[1])
    while len(watcher.latency_ms) < sent and time.monotonic() < deadline:
        time.sleep(0.05)  # the last setpoints in flight
    got, bulk_seen = watcher.take()
    if bulk is not None:
        bulk.terminate()
        bulk.communicate(timeout=10)
    assert got, "no setpoint arrived"
    return {
        "sent": sent, "received": len(got), "bulk_MiB_s": bulk_seen * 64 / 1024 / RUN_S,
        "p50": percentile(got, 50), "p99": percentile(got, 99), "max": max(got),
    }  # fmt: skip


def test_setpoints_keep_their_latency_beside_a_saturating_block_publisher(rig: Rig) -> None:
    watcher = Watcher(rig)
    try:
        runs = {name: run_once(rig, watcher, prio) for name, prio in RUNS}
    finally:
        watcher.close()
    print()
    for name, r in runs.items():
        print(
            f"qos: {name}: setpoints {r['received']}/{r['sent']}, latency p50 {r['p50']:.2f} / p99 {r['p99']:.2f} / "
            f"max {r['max']:.2f} ms; bulk received {r['bulk_MiB_s']:.0f} MiB/s"
        )
    other = runs["bulk on DATA_LOW"]
    assert other["bulk_MiB_s"] > 1.0, "the bulk publisher never loaded the link"
    assert other["received"] == other["sent"], "setpoints lost (they block, so none may be)"
    assert other["p99"] <= P99_LIMIT_MS, other

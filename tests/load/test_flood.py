"""A hostile flood on a running rig: the embedded default driving with the seat active, and one
process putting malformed and extreme messages on every key as fast as it can (tests/load/flood.py).

The seat must stay ACTIVE with no write gap above 2 frames, or — if the host truly cannot keep
up — be parked by the watchdog: never latched in FAULT, never frozen tilted. Every service must
stay alive. The emulator runs at a real-time priority above the platform's, as the hardware it
stands in for effectively does. The figures are printed (pytest -s)."""

from __future__ import annotations

import itertools
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from drivesim.common.bus import Bus
from drivesim.common.messages import ControlRequest
from drivesim.common.runtime import wait_until
from tests.conftest import Rig, child_env
from tests.support.arming import arm_until_active

pytestmark = pytest.mark.slow

FLOOD_S = float(os.environ.get("DRIVESIM_FLOOD_S", "60"))
FRAME_S = 1 / 90
SERVICES = (("physics", "main"), ("input", "main"), ("cueing", "study"), ("platform", "main"),
            ("recorder", "main"), ("viewer", "main"), ("emulator", "main"))  # fmt: skip


def control(bus: Bus, service: str, op: str, **args: object) -> dict:
    res = bus.query("control", ControlRequest(op=op, args=dict(args), origin="test_flood"), service=service,
                    instance="main", timeout_s=5.0)  # fmt: skip
    assert res.replies, f"{service} did not answer {op}: {res.errors}"
    reply = res.replies[0][1]
    assert reply.ok, reply.error
    return dict(reply.result)


def write_times(bus: Bus, since: int) -> list[float]:
    """The emulator's receive times of every whole write of targets from index ``since`` on."""
    times: list[float] = []
    while True:
        chunk = control(bus, "emulator", "frames", since_index=since)
        times += [float(f[0]) for f in chunk["frames"]]
        since = int(chunk["next_index"])
        if since >= int(chunk["total"]):
            return times


def test_a_hostile_flood_neither_faults_nor_stalls_the_seat(bare_rig: Rig, tmp_path: Path) -> None:
    rig = bare_rig
    with open(tmp_path / "up.log", "wb") as log:
        rig.drivesim("up", stdout=log, stderr=subprocess.STDOUT)
    with rig.client() as bus:
        assert wait_until(lambda: bool(bus.query("status", service="platform", instance="main").replies), 60)
        arm_until_active(bus, 60.0)
        since = int(control(bus, "emulator", "frames", since_index=0, max=1)["total"])
        # The flood puts on platform/state and platform/events too (anyone may, on an open rig):
        # what the platform really does is asked of it (its status queryable, which a put cannot
        # answer) and seen by the emulator (the writes that reached the "hardware").
        flood = subprocess.Popen(
            [sys.executable, "-m", "tests.load.flood", "--rig", rig.name, "--router", rig.router,
             "--seconds", str(FLOOD_S)],
            env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        seen: list[tuple[str, str]] = []  # (mode, last transition's reason), sampled
        unanswered = 0
        while flood.poll() is None:
            res = bus.query("status", service="platform", instance="main", timeout_s=2.0).replies
            if res:
                seen.append((str(res[0][1].detail["mode"]), str(res[0][1].detail["reason"])))
            else:
                unanswered += 1
            time.sleep(0.2)
        out, err = flood.communicate(timeout=30)
        assert flood.returncode == 0, err[-2000:]
        res = bus.query("status", service="platform", instance="main", timeout_s=5.0).replies
        assert res, "the platform does not answer after the flood"
        seen.append((str(res[0][1].detail["mode"]), str(res[0][1].detail["reason"])))
        writes = write_times(bus, since)
        final_positions = (
            bus.query("status", service="emulator", instance="main", timeout_s=5.0).replies[0][1].detail["positions"]
        )
        alive = {f"{s}/{i}": bool(bus.query("status", service=s, instance=i, timeout_s=5.0).replies)
                 for s, i in SERVICES}  # fmt: skip

    gaps = sorted(b - a for a, b in itertools.pairwise(writes))
    max_gap = gaps[-1] if gaps else float("inf")
    sent = re.search(r"flood: (\d+) messages on (\d+) keys in ([\d.]+) s \((\d+)/s\)", out)
    modes = [m for m, _ in seen]
    print(
        f"\nflood: {sent.group(0) if sent else out.strip()}\n"
        f"platform: {len(writes)} writes, write gap p50 {gaps[len(gaps) // 2] * 1e3:.1f} ms, "
        f"p99 {gaps[int(len(gaps) * 0.99)] * 1e3:.1f} ms, max {max_gap * 1e3:.1f} ms; modes seen "
        f"{sorted(set(seen))}; at the end {seen[-1]}; status unanswered {unanswered} of {len(seen) + unanswered}; "
        f"alive {alive}"
    )
    assert sent is not None and int(sent.group(1)) > 0
    assert all(alive.values()), alive
    # FAULT only as the end of an open-loop park (read-back starved): the seat is then down.
    assert all(r == "feedback_lost" for m, r in seen if m == "fault"), seen
    if "fault" in modes:
        assert all(abs(p - 512) <= 4 for p in final_positions), final_positions
    if all(m == "active" for m in modes):
        assert max_gap <= 2 * FRAME_S + 0.001, f"write gap {max_gap * 1e3:.1f} ms"
    else:
        # The host could not keep up: then the seat was parked (the watchdog, or read-back lost).
        assert all(r in ("watchdog", "feedback_lost") for m, r in seen if m in ("parking", "parked")), seen

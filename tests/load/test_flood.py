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
from drivesim.common.messages import ControlRequest, PlatformMode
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
        states = bus.subscriber("platform_state", "queue")
        events = bus.subscriber("platform_events", "queue")
        flood = subprocess.run(
            [sys.executable, "-m", "tests.load.flood", "--rig", rig.name, "--router", rig.router,
             "--seconds", str(FLOOD_S)],
            env=child_env(), capture_output=True, text=True, timeout=FLOOD_S + 120,
        )  # fmt: skip
        assert flood.returncode == 0, flood.stderr[-2000:]
        time.sleep(0.5)  # the last states of the flood's end reach this process
        modes = [s.msg.mode for s in states.drain()]
        transitions = [(e.msg.from_mode, e.msg.to_mode, e.msg.reason) for e in events.drain()]
        writes = write_times(bus, since)
        alive = {f"{s}/{i}": bool(bus.query("status", service=s, instance=i, timeout_s=5.0).replies)
                 for s, i in SERVICES}  # fmt: skip
        end_mode = modes[-1] if modes else None

    gaps = sorted(b - a for a, b in itertools.pairwise(writes))
    max_gap = gaps[-1] if gaps else float("inf")
    sent = re.search(r"flood: (\d+) messages on (\d+) keys in ([\d.]+) s \((\d+)/s\)", flood.stdout)
    print(
        f"\nflood: {sent.group(0) if sent else flood.stdout.strip()}\n"
        f"platform: {len(writes)} writes, write gap p50 {gaps[len(gaps) // 2] * 1e3:.1f} ms, "
        f"p99 {gaps[int(len(gaps) * 0.99)] * 1e3:.1f} ms, max {max_gap * 1e3:.1f} ms; mode at the end "
        f"{end_mode.value if end_mode else None}; transitions {transitions}; alive {alive}"
    )
    assert sent is not None and int(sent.group(1)) > 0
    assert all(alive.values()), alive
    assert PlatformMode.FAULT not in modes and not any(to is PlatformMode.FAULT for _, to, _ in transitions)
    if end_mode is PlatformMode.ACTIVE and all(to is not PlatformMode.PARKING for _, to, _ in transitions):
        assert max_gap <= 2 * FRAME_S + 0.001, f"write gap {max_gap * 1e3:.1f} ms"
    else:
        # The host could not keep up: then the watchdog parked the seat, nothing else.
        assert all(reason == "watchdog" for _, to, reason in transitions if to is PlatformMode.PARKING), transitions
        assert end_mode in (PlatformMode.PARKING, PlatformMode.PARKED, PlatformMode.ACTIVE), end_mode

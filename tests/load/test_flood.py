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
import uuid
from dataclasses import dataclass
from pathlib import Path

import pytest

from drivesim.common.bus import Bus
from drivesim.common.messages import ControlRequest
from drivesim.common.runtime import wait_until
from tests.conftest import Rig, child_env, free_port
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


@dataclass
class FloodRun:
    out: str
    seen: list[tuple[str, str]]
    writes: list[float]
    final_positions: list[float]
    alive: dict[str, bool]


@pytest.fixture(scope="module")
def flood_run(tmp_path_factory: pytest.TempPathFactory) -> FloodRun:
    """One 60 s flood on a running embedded rig, shared by the tests below."""
    rig = Rig(name=f"t{uuid.uuid4().hex[:10]}", router=f"tcp/127.0.0.1:{free_port()}")
    tmp_path = tmp_path_factory.mktemp("flood")
    run_dir = tmp_path_factory.mktemp("run")  # the platform's port claim stays in the test's own folder
    run_dir.chmod(0o700)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("XDG_RUNTIME_DIR", str(run_dir))
        try:
            return _flood(rig, tmp_path)
        finally:
            rig.stop_all()


def _flood(rig: Rig, tmp_path: Path) -> FloodRun:
    # The embedded default, but with its own pty, viewer ports and recording folder: nothing it
    # uses is shared with another rig on this machine.
    rig_file = tmp_path / "rig.toml"
    link = tmp_path / "smc3"
    rig_file.write_text(
        f'[services.emulator]\nlink = "{link}"\n[services.platform]\nserial_port = "{link}"\n'
        f'[services.viewer]\nport = 0\ndriver_port = 0\n[services.recorder]\noutput_dir = "{tmp_path / "runs"}"\n'
    )
    with open(tmp_path / "up.log", "wb") as log:
        rig.drivesim("up", "--config", str(rig_file), stdout=log, stderr=subprocess.STDOUT)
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

    return FloodRun(out, seen, writes, list(final_positions), alive)


def _gaps(run: FloodRun) -> list[float]:
    return sorted(b - a for a, b in itertools.pairwise(run.writes))


@pytest.mark.xfail(
    strict=False,
    reason="issue #17, open: quiet runs park or stay ACTIVE, but on a machine shared with other real-time work "
    "the flood can still end in a false tracking_error or motor_power_lost FAULT with the seat held where it "
    "stands (docs/platform.md, 'A hostile flood'); every service stays alive",
)
def test_a_hostile_flood_kills_no_service_and_never_leaves_the_seat_latched_where_it_stands(
    flood_run: FloodRun,
) -> None:
    run = flood_run
    gaps = _gaps(run)
    sent = re.search(r"flood: (\d+) messages on (\d+) keys in ([\d.]+) s \((\d+)/s\)", run.out)
    modes = [m for m, _ in run.seen]
    print(
        f"\nflood: {sent.group(0) if sent else run.out.strip()}\n"
        f"platform: {len(run.writes)} writes, write gap p50 {gaps[len(gaps) // 2] * 1e3:.1f} ms, "
        f"p99 {gaps[int(len(gaps) * 0.99)] * 1e3:.1f} ms, max {gaps[-1] * 1e3:.1f} ms; modes seen "
        f"{sorted(set(run.seen))}; at the end {run.seen[-1]}; alive {run.alive}"
    )
    assert sent is not None and int(sent.group(1)) > 0
    assert all(run.alive.values()), run.alive
    # FAULT only as the end of an open-loop park (read-back starved): the seat is then down.
    assert all(r == "feedback_lost" for m, r in run.seen if m == "fault"), run.seen
    if "fault" in modes:
        assert all(abs(p - 512) <= 4 for p in run.final_positions), run.final_positions
    # A park only from the watchdog or lost read-back: nothing the flood said moved the seat.
    assert all(r in ("watchdog", "feedback_lost", "soft_start_done", "park_done") for m, r in run.seen), run.seen


@pytest.mark.xfail(
    strict=False,
    reason="issue #17: under the flood the emulator still sees write gaps of 0.2-0.45 s on this 2-core VM; the "
    "platform loop's slow steps are spent blocked, not computing (docs/platform.md, 'A hostile flood')",
)
def test_while_active_under_the_flood_no_write_gap_exceeds_two_frames(flood_run: FloodRun) -> None:
    modes = [m for m, _ in flood_run.seen]
    if not all(m == "active" for m in modes):
        pytest.skip("the seat was parked: the other outcome the issue allows")
    gaps = _gaps(flood_run)
    assert gaps[-1] <= 2 * FRAME_S + 0.001, f"write gap {gaps[-1] * 1e3:.1f} ms"

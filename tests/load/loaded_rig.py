"""The embedded default rig driving with the seat ACTIVE while something loads the machine or the
bus; what the seat did meanwhile, as the platform and the emulator (the "hardware") saw it.

Shared by the hostile-flood test and the overloaded-host test: the rig gets its own pty, viewer
ports, recording folder and port-claim folder, so nothing it uses is shared with another rig on
this machine. The emulator runs at a real-time priority above the platform's (the profile), as
the hardware it stands in for effectively does.
"""

from __future__ import annotations

import subprocess
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from drivesim.common.bus import Bus
from drivesim.common.messages import ControlRequest
from drivesim.common.runtime import wait_until
from drivesim.common.security import rig_identities
from drivesim.services import certs
from drivesim.services.registry import SERVICES as REGISTRY
from tests.conftest import Rig, free_port
from tests.support.arming import arm_until_active

FRAME_S = 1 / 90
SERVICES = (("physics", "main"), ("input", "main"), ("cueing", "study"), ("platform", "main"),
            ("recorder", "main"), ("viewer", "main"), ("emulator", "main"))  # fmt: skip
# A park or a FAULT is allowed only for these reasons: the watchdog (frames stopped coming),
# lost read-back, and the ends of a soft start or park. Nothing the load said moved the seat.
SAFE_REASONS = ("watchdog", "feedback_lost", "soft_start_done", "park_done")


def control(bus: Bus, service: str, op: str, **args: object) -> dict:
    res = bus.query("control", ControlRequest(op=op, args=dict(args), origin="tests.load"), service=service,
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
class LoadedRun:
    load_output: str  # what the load process printed
    seen: list[tuple[str, str]]  # (platform mode, last transition's reason), sampled every 0.2 s
    writes: list[float]  # the emulator's receive time of each write of targets
    final_positions: list[float]  # motor counts at the end
    alive: dict[str, bool]  # service/instance → answered a status query at the end


def run_loaded(
    tmp_path_factory: pytest.TempPathFactory,
    name: str,
    start_load: Callable[[Rig], subprocess.Popen],
    secured: bool = False,
) -> LoadedRun:
    """Start the rig, arm the seat until ACTIVE, start the load, watch until the load ends.
    ``secured``: mutual TLS and the router's access list, a certificate per identity (``rig.certs``)."""
    tmp_path = tmp_path_factory.mktemp(name)
    if secured:
        folder = tmp_path / "certs"
        certs.init(folder, rig_identities(REGISTRY), certs.rig_addresses(None))
        rig = Rig(name=f"t{uuid.uuid4().hex[:10]}", router=f"tls/127.0.0.1:{free_port()}", certs=str(folder))
    else:
        rig = Rig(name=f"t{uuid.uuid4().hex[:10]}", router=f"tcp/127.0.0.1:{free_port()}")
    run_dir = tmp_path_factory.mktemp("run")  # the platform's port claim stays in the test's own folder
    run_dir.chmod(0o700)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("XDG_RUNTIME_DIR", str(run_dir))
        try:
            return _run(rig, tmp_path, start_load)
        finally:
            rig.stop_all()


def _run(rig: Rig, tmp_path: Path, start_load: Callable[[Rig], subprocess.Popen]) -> LoadedRun:
    rig_file = tmp_path / "rig.toml"
    link = tmp_path / "smc3"
    secured = f'[zenoh]\nrouter = "{rig.router}"\ncerts = "{rig.certs}"\n' if rig.certs else ""
    rig_file.write_text(
        f'{secured}[services.emulator]\nlink = "{link}"\n[services.platform]\nserial_port = "{link}"\n'
        f'[services.viewer]\nport = 0\ndriver_port = 0\n[services.recorder]\noutput_dir = "{tmp_path / "runs"}"\n'
    )
    with open(tmp_path / "up.log", "wb") as log:
        rig.drivesim("up", "--config", str(rig_file), stdout=log, stderr=subprocess.STDOUT)
    with rig.client() as bus:
        assert wait_until(lambda: bool(bus.query("status", service="platform", instance="main").replies), 60)
        arm_until_active(bus, 60.0)
        since = int(control(bus, "emulator", "frames", since_index=0, max=1)["total"])
        # What the platform really does is asked of it (its status queryable, which a put on
        # platform/state cannot answer) and seen by the emulator (the writes that reached it).
        load = start_load(rig)
        seen: list[tuple[str, str]] = []
        while load.poll() is None:
            res = bus.query("status", service="platform", instance="main", timeout_s=2.0).replies
            if res:
                seen.append((str(res[0][1].detail["mode"]), str(res[0][1].detail["reason"])))
            time.sleep(0.2)
        out, err = load.communicate(timeout=30)
        assert load.returncode == 0, err[-2000:]
        res = bus.query("status", service="platform", instance="main", timeout_s=5.0).replies
        assert res, "the platform does not answer after the load"
        seen.append((str(res[0][1].detail["mode"]), str(res[0][1].detail["reason"])))
        writes = write_times(bus, since)
        final_positions = (
            bus.query("status", service="emulator", instance="main", timeout_s=5.0).replies[0][1].detail["positions"]
        )
        alive = {f"{s}/{i}": bool(bus.query("status", service=s, instance=i, timeout_s=5.0).replies)
                 for s, i in SERVICES}  # fmt: skip
    return LoadedRun(out, seen, writes, list(final_positions), alive)


def check_never_latched_where_it_stands(run: LoadedRun) -> None:
    """Every service alive; FAULT only as the end of an open-loop park (the seat then down); a park
    only for a safe reason."""
    assert all(run.alive.values()), run.alive
    assert all(r == "feedback_lost" for m, r in run.seen if m == "fault"), run.seen
    if any(m == "fault" for m, _ in run.seen):
        assert all(abs(p - 512) <= 4 for p in run.final_positions), run.final_positions
    assert all(r in SAFE_REASONS for _m, r in run.seen), run.seen


def write_gaps(run: LoadedRun) -> list[float]:
    return sorted(b - a for a, b in zip(run.writes, run.writes[1:], strict=False))


def describe(run: LoadedRun) -> str:
    gaps = write_gaps(run)
    return (
        f"platform: {len(run.writes)} writes, write gap p50 {gaps[len(gaps) // 2] * 1e3:.1f} ms, "
        f"p99 {gaps[int(len(gaps) * 0.99)] * 1e3:.1f} ms, max {gaps[-1] * 1e3:.1f} ms; modes seen "
        f"{sorted(set(run.seen))}; at the end {run.seen[-1]}; alive {run.alive}"
    )

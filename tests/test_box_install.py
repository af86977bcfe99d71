"""The box by the seat installs only the core (docs/box.md): this installs it into a fresh virtual
environment, from a copy of this source tree, and runs the router, the SMC3 emulator and the
platform service from that environment alone, as the box would; the platform opens the
emulator's pty through pyserial and reports the link up. The install uses pip's cache and the
configured indexes, like `.ci/run`; it takes about a minute, most of it pip.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import tomllib
import uuid
from pathlib import Path

import pytest

from drivesim.common.bus import Bus
from drivesim.common.config import RigConfig
from drivesim.common.runtime import wait_until
from drivesim.services.launcher import wait_for_tcp

from .conftest import child_env, free_port

# Slow (pip), but nothing in it is timed or real-time (--no-realtime): it may run beside the lane.
pytestmark = [pytest.mark.slow, pytest.mark.beside_ok]

REPO = Path(__file__).resolve().parent.parent
NOT_SOURCE = shutil.ignore_patterns(
    ".git", ".venv", ".node", "runs", "build", "dist", "*.egg-info", "__pycache__", ".*_cache", ".hypothesis", "*.mcap"
)


def _name(requirement: str) -> str:
    """The distribution name of a requirement, normalised as pip lists it."""
    for sep in "=<>!~[; ":
        requirement = requirement.split(sep, 1)[0]
    return requirement.lower().replace("_", "-")


@pytest.fixture(scope="module")
def box_venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh environment with `pip install .` (no extras) of this tree."""
    here = tmp_path_factory.mktemp("box")
    src = here / "src"
    shutil.copytree(REPO, src, ignore=NOT_SOURCE)
    venv = here / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    done = subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "--quiet", str(src)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return venv


def _box_env() -> dict[str, str]:
    env = child_env()
    env.pop("PYTHONPATH", None)  # nothing from this tree: only what the box environment installed
    env.pop("DRIVESIM_CONFIG", None)
    return env


def test_the_core_install_is_the_core_dependencies_and_nothing_else(box_venv: Path) -> None:
    listed = subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(box_venv / "bin" / "python"), "list", "--format=json"],
        capture_output=True,
        text=True,
        check=True,
    )
    installed = {_name(p["name"]) for p in json.loads(listed.stdout)} - {"pip", "setuptools", "wheel"}
    core = {_name(r) for r in tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]}
    assert installed == core | {"drivesim"}
    # And a PC command says what to install instead of failing on an import.
    analyze = subprocess.run(
        [str(box_venv / "bin" / "drivesim"), "analyze", str(REPO / "tests" / "data" / "process_replay.mcap")],
        capture_output=True,
        text=True,
        env=_box_env(),
        timeout=60,
    )
    assert analyze.returncode == 2 and "pip install 'drivesim[reports]'" in analyze.stderr, analyze.stderr


def test_the_platform_runs_alone_from_the_core_install_against_the_emulator(box_venv: Path, tmp_path: Path) -> None:
    drivesim = str(box_venv / "bin" / "drivesim")
    rig = [f"--rig=t{uuid.uuid4().hex[:10]}", f"--router=tcp/127.0.0.1:{free_port()}"]
    router_endpoint = rig[1].split("=", 1)[1]
    link = tmp_path / "smc3"
    procs: list[subprocess.Popen[bytes]] = []

    def start(*args: str) -> subprocess.Popen[bytes]:
        proc = subprocess.Popen([drivesim, *args, *rig], env=_box_env(), cwd=tmp_path)
        procs.append(proc)
        return proc

    try:
        start("router")
        assert wait_for_tcp(router_endpoint, 30.0), "the router did not start"
        start("run", "emulator", "--set", f'link="{link}"', "--no-realtime")
        platform = start("run", "platform", "--set", f'serial_port="{link}"', "--no-realtime")
        cfg = RigConfig().with_overrides(rig=rig[0].split("=", 1)[1], router=router_endpoint)
        with Bus.open(cfg, "client") as bus:

            def platform_detail() -> dict[str, object]:
                res = bus.query("status", timeout_s=1.0, service="platform", instance="main")
                return dict(res.replies[0][1].detail) if res.replies else {}

            assert wait_until(lambda: platform_detail().get("link_ok") is True, 60.0), platform_detail()
        # The box's own tools: the operator's commands work from the core install too.
        state = subprocess.run(
            [drivesim, "platform", "state", *rig], capture_output=True, text=True, env=_box_env(), timeout=60
        )
        assert state.returncode == 0, state.stderr
        assert json.loads(state.stdout)["active"] == "study"
        status = subprocess.run(
            [drivesim, "status", "--json", *rig], capture_output=True, text=True, env=_box_env(), timeout=60
        )
        assert {r["service"] for r in json.loads(status.stdout)} >= {"router", "emulator", "platform"}
        platform.send_signal(signal.SIGTERM)
        assert platform.wait(timeout=30) == 0
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in procs:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

"""Shared fixtures: a real Zenoh router in its own process on a free port, and helpers to start
and reap drivesim processes. Every test gets its own rig name and port, so tests run beside a
live stack and in parallel without colliding."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh

from drivesim.common.bus import Bus
from drivesim.common.config import RigConfig, ZenohSection
from drivesim.common.runtime import wait_until
from drivesim.services.launcher import wait_for_tcp
from tests.support.processes import stop_all

REPO = Path(__file__).resolve().parent.parent
SUPPORT = REPO / "tests" / "support"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Every slow test (real processes, a browser, real-time timing) in one lane: under
    ``--dist loadgroup`` they run one after another on one worker, never beside each other; the
    quick tests share the other worker (two cores: two such suites at once make timing lie). A slow
    test marked ``beside_ok`` (it times nothing and runs no real-time process) may run in either."""
    for item in items:
        if item.get_closest_marker("slow") is not None and item.get_closest_marker("beside_ok") is None:
            item.add_marker(pytest.mark.xdist_group("serial"))


@pytest.fixture(autouse=True)
def _own_runtime_dir(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    """Each test's processes get a runtime folder of their own ($XDG_RUNTIME_DIR, inherited by
    every child): a platform one test kills -9 leaves its port claim there, not in the machine's
    /run/drivesim, where it would (rightly) keep the next test's platform from opening the port."""
    run = tmp_path_factory.mktemp("run")
    run.chmod(0o700)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(run))


def free_port(host: str = "127.0.0.1", udp: bool = False) -> int:
    """A port nothing listens on now, on ``host`` (TCP, or UDP with ``udp``): the one helper for
    every test that needs one."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM if udp else socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def child_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(SUPPORT), env.get("PYTHONPATH", "")]))
    env.setdefault("DRIVESIM_LOG", "INFO")
    env.update(extra)
    return env


@dataclass
class Rig:
    """A rig for one test: name, router endpoint, and the processes the test started."""

    name: str
    router: str
    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)
    certs: str = ""  # a secured rig's certificate folder (drivesim certs init): its client is the operator

    @property
    def cfg(self) -> RigConfig:
        return RigConfig(zenoh=ZenohSection(certs=self.certs)).with_overrides(rig=self.name, router=self.router)

    @property
    def args(self) -> list[str]:
        return ["--rig", self.name, "--router", self.router]

    def drivesim(self, *args: str, **popen: object) -> subprocess.Popen[bytes]:
        """Start `drivesim ARGS --rig ... --router ...` as a child process we own."""
        proc = subprocess.Popen(
            [sys.executable, "-m", "drivesim.services.cli", *args, *self.args],
            env=child_env(),
            **popen,  # type: ignore[call-overload]
        )
        self.procs.append(proc)
        return proc

    def run_cli(self, *args: str, timeout: float = 30.0) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "drivesim.services.cli", *args, *self.args],
            env=child_env(),
            capture_output=True,
            text=True,
            timeout=timeout,
        )

    def client(self, wait_s: float = 30.0) -> Bus:
        """A client session, once the rig's router accepts it (a router the test has just
        started may take seconds to listen on a busy machine)."""
        deadline = time.monotonic() + wait_s
        while True:
            try:
                return Bus.open(self.cfg, "client")
            except zenoh.ZError as exc:
                if "Unable to connect" not in str(exc) or time.monotonic() > deadline:
                    raise

    def stop_all(self) -> None:
        stop_all(self.procs)


@pytest.fixture
def rig() -> Iterator[Rig]:
    """A rig with its router already running (as its own process, like `drivesim up` does)."""
    r = Rig(name=f"t{uuid.uuid4().hex[:10]}", router=f"tcp/127.0.0.1:{free_port()}")
    r.drivesim("router")
    if not wait_for_tcp(r.router, 15.0):
        r.stop_all()
        pytest.fail("the router did not start")
    # Listening comes a moment before the router's own liveliness token: wait for that too, so a
    # test that lists what is live finds the router.
    with r.client() as bus:
        if not wait_until(lambda: ("router", "main") in bus.alive(0.5), 15.0):
            r.stop_all()
            pytest.fail("the router listens but is not live on its rig")
    try:
        yield r
    finally:
        r.stop_all()


@pytest.fixture
def bare_rig() -> Iterator[Rig]:
    """A rig name and free port with nothing started (for tests of `drivesim up`)."""
    r = Rig(name=f"t{uuid.uuid4().hex[:10]}", router=f"tcp/127.0.0.1:{free_port()}")
    try:
        yield r
    finally:
        r.stop_all()

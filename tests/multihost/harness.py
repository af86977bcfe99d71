"""Test hosts made of network namespaces: the box (platform + emulator) alone in a namespace of
its own with its own address, joined to the root namespace (the PC) by a veth pair; a rig file
with both hosts, mutual TLS and the ACL; and a userspace TCP proxy that delays the box's link.

Everything created here is removed by ``close()`` (namespace, veth, processes), which the
fixtures call in their teardown, on failure too. Addresses are 10.x addresses on the veth we
make; nothing talks to any other interface.
"""

from __future__ import annotations

import contextlib
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from drivesim.common.bus import Bus
from drivesim.common.config import RigConfig, load_rig
from drivesim.common.security import rig_identities
from drivesim.services import certs
from drivesim.services.launcher import wait_for_tcp
from drivesim.services.registry import SERVICES
from tests.conftest import free_port
from tests.support.processes import stop_all

REPO = Path(__file__).resolve().parents[2]


def netns_unavailable() -> str:
    """Why network namespaces cannot be used here ('' if they can)."""
    if os.geteuid() != 0:
        return "needs root (ip netns, veth)"
    if shutil.which("ip") is None:
        return "needs the ip command (iproute2)"
    probe = f"dsprobe{uuid.uuid4().hex[:6]}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"ip netns is unavailable: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return ""


def sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True, text=True)


@dataclass
class Link:
    """A namespace ``box`` joined to the root namespace by a veth pair on 10.77.<n>.0/24."""

    ns: str
    veth_pc: str
    veth_box: str
    pc_addr: str
    box_addr: str

    @classmethod
    def create(cls) -> Link:
        tag = uuid.uuid4().hex[:6]
        n = random.randint(1, 250)
        link = cls(f"dsbox{tag}", f"dsp{tag}", f"dsb{tag}", f"10.77.{n}.1", f"10.77.{n}.2")
        try:
            sh("ip", "netns", "add", link.ns)
            sh("ip", "link", "add", link.veth_pc, "type", "veth", "peer", "name", link.veth_box)
            sh("ip", "link", "set", link.veth_box, "netns", link.ns)
            sh("ip", "addr", "add", f"{link.pc_addr}/24", "dev", link.veth_pc)
            sh("ip", "link", "set", link.veth_pc, "up")
            sh("ip", "netns", "exec", link.ns, "ip", "addr", "add", f"{link.box_addr}/24", "dev", link.veth_box)
            sh("ip", "netns", "exec", link.ns, "ip", "link", "set", link.veth_box, "up")
            sh("ip", "netns", "exec", link.ns, "ip", "link", "set", "lo", "up")
        except BaseException:
            link.close()
            raise
        return link

    def cut(self) -> None:
        sh("ip", "link", "set", self.veth_pc, "down")

    def restore(self) -> None:
        sh("ip", "link", "set", self.veth_pc, "up")

    def close(self) -> None:
        # Deleting the namespace deletes its end of the veth, and with it the pair.
        subprocess.run(["ip", "netns", "del", self.ns], capture_output=True)
        subprocess.run(["ip", "link", "del", self.veth_pc], capture_output=True)


@dataclass
class Processes:
    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)

    def start(self, argv: list[str], ns: str | None = None, log: Path | None = None) -> subprocess.Popen[bytes]:
        full = (["ip", "netns", "exec", ns] if ns else []) + argv
        out = open(log, "ab") if log else subprocess.DEVNULL  # noqa: SIM115 - closed with the process
        env = dict(os.environ, DRIVESIM_LOG="INFO", PYTHONPATH=str(REPO))
        proc = subprocess.Popen(full, stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        self.procs.append(proc)
        return proc

    def stop_all(self) -> None:
        stop_all(self.procs, timeout_s=6.0, whole_group=True)  # each host's process leads its own session


def drivesim(*args: str) -> list[str]:
    return [sys.executable, "-m", "drivesim.services.cli", *args]


def make_certs(folder: Path, addresses: list[str]) -> Path:
    certs.init(folder, rig_identities(SERVICES), [*certs.rig_addresses(None), *addresses])
    return folder


BOX_PROFILE = """\
# Test profile: the router on the PC, the platform and its emulator on the box. The test is
# the cueing service (it publishes commands as the cueing identity).
name = "box-only"
router_host = "pc"

[[process]]
service = "emulator"
host = "box"

[[process]]
service = "platform"
host = "box"
"""


@dataclass
class MultiRig:
    """One rig spread over the root namespace (pc) and the box namespace."""

    link: Link
    folder: Path
    certs_dir: Path
    name: str = field(default_factory=lambda: f"m{uuid.uuid4().hex[:8]}")
    port: int = 0
    lease_ms: int = 1000
    procs: Processes = field(default_factory=Processes)

    def __post_init__(self) -> None:
        self.port = self.port or free_port(self.link.pc_addr)
        self.serial = f"/tmp/drivesim-smc3-{self.name}"
        self.rig_file = self.folder / "rig.toml"
        self.rig_file.write_text(
            f"""\
[rig]
name = "{self.name}"
profile = "two-host"

[hosts]
pc = "{self.link.pc_addr}"
box = "{self.link.box_addr}"

[zenoh]
router = "tls/{self.link.pc_addr}:{self.port}"
certs = "{self.certs_dir}"
lease_ms = {self.lease_ms}

[services.platform]
serial_port = "{self.serial}"
watchdog_ms = 150

[services.emulator]
link = "{self.serial}"

[services.recorder]
output_dir = "{self.folder / "runs"}"
"""
        )
        self.box_profile = self.folder / "box-only.toml"
        self.box_profile.write_text(BOX_PROFILE)

    @property
    def router(self) -> str:
        return f"tls/{self.link.pc_addr}:{self.port}"

    @property
    def cfg(self) -> RigConfig:
        return load_rig(self.rig_file)

    def up(self, host: str, profile: str, router: str | None = None) -> subprocess.Popen[bytes]:
        """`drivesim up --host HOST` on that host (the box in its namespace)."""
        args = ["up", "--profile", profile, "--host", host, "--config", str(self.rig_file)]
        if router:
            args += ["--router", router]
        ns = self.link.ns if host == "box" else None
        # As deploy/systemd/drivesim-platform.service runs it: the box's part at a higher priority.
        argv = ["nice", "-n", "-10", *drivesim(*args)] if host == "box" else drivesim(*args)
        proc = self.procs.start(argv, ns=ns, log=self.folder / f"{host}.log")
        if host == "pc" and not wait_for_tcp(self.router, 15.0):
            raise RuntimeError(f"the router did not come up; see {self.folder / 'pc.log'}")
        return proc

    def client(self, identity: str, router: str | None = None) -> Bus:
        cfg = self.cfg.with_overrides(router=router) if router else self.cfg
        return Bus.open(cfg, "client", identity=identity)

    def close(self) -> None:
        self.procs.stop_all()


class DelayProxy:
    """A TCP proxy on the box's path that delays every chunk by ``delay_s`` ± ``jitter_s``
    (uniform; order kept, as on one TCP stream) in both directions.

    Loss on a TCP link is never seen as a missing message: the segment is resent and everything
    behind it waits (head-of-line blocking). So a "lost" chunk here (probability ``loss``) is
    held for one retransmission: a round trip plus the fast-retransmit wait, modelled as
    ``4 × delay_s`` on top of its delay — and the chunks behind it wait with it.
    """

    def __init__(
        self,
        listen: tuple[str, int],
        target: tuple[str, int],
        delay_s: float,
        jitter_s: float,
        loss: float,
        seed: int = 1,
    ) -> None:
        self.target = target
        self.delay_s, self.jitter_s, self.loss = delay_s, jitter_s, loss
        self.retransmit_s = 4 * delay_s
        self._rng = random.Random(seed)
        self._rng_lock = threading.Lock()
        self.chunks = 0
        self.lost = 0
        self._stop = threading.Event()
        self._server = socket.create_server(listen)
        self._server.settimeout(0.2)
        self._threads: list[threading.Thread] = []
        self._sockets: list[socket.socket] = []
        self._spawn(self._accept)

    def _spawn(self, fn: object, *args: object) -> None:
        t = threading.Thread(target=fn, args=args, daemon=True)  # type: ignore[arg-type]
        t.start()
        self._threads.append(t)

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            try:
                upstream = socket.create_connection(self.target, timeout=2)
            except OSError:
                conn.close()
                continue
            for s in (conn, upstream):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                s.settimeout(None)
                self._sockets.append(s)
            self._pipe(conn, upstream)
            self._pipe(upstream, conn)

    def _hold_s(self) -> float:
        with self._rng_lock:
            self.chunks += 1
            hold = self.delay_s + self._rng.uniform(-self.jitter_s, self.jitter_s)
            if self._rng.random() < self.loss:
                self.lost += 1
                hold += self.retransmit_s
            return hold

    def _pipe(self, src: socket.socket, dst: socket.socket) -> None:
        queue: deque[tuple[float, bytes]] = deque()
        cond = threading.Condition()

        def reader() -> None:
            last_release = 0.0
            while not self._stop.is_set():
                try:
                    data = src.recv(65536)
                except OSError:
                    data = b""
                if not data:
                    with cond:
                        queue.append((0.0, b""))
                        cond.notify()
                    return
                release = max(last_release, time.monotonic() + self._hold_s())
                last_release = release
                with cond:
                    queue.append((release, data))
                    cond.notify()

        def writer() -> None:
            while True:
                with cond:
                    while not queue:
                        cond.wait(0.2)
                        if self._stop.is_set():
                            return
                    release, data = queue[0]
                    wait = release - time.monotonic()
                    if data and wait > 0:
                        cond.wait(wait)
                        continue
                    queue.popleft()
                if not data:
                    for s in (dst, src):
                        with contextlib.suppress(OSError):
                            s.shutdown(socket.SHUT_RDWR)
                    return
                try:
                    dst.sendall(data)
                except OSError:
                    return

        self._spawn(reader)
        self._spawn(writer)

    def close(self) -> None:
        self._stop.set()
        self._server.close()
        for s in self._sockets:
            with contextlib.suppress(OSError):
                s.close()
        for t in self._threads:
            t.join(1.0)


class ProxyProcess:
    """The DelayProxy in a process of its own (niced like the box), so the test's own threads
    never hold up the "network"; counts come back in a JSON file when it stops."""

    def __init__(self, folder: Path, listen: tuple[str, int], target: tuple[str, int], delay_s: float,
                 jitter_s: float, loss: float) -> None:  # fmt: skip
        self.stats_file = folder / f"proxy-{listen[1]}.json"
        ends = [f"{listen[0]}:{listen[1]}", f"{target[0]}:{target[1]}"]
        argv = ["nice", "-n", "-10", sys.executable, "-m", "tests.multihost.harness", self.stats_file.as_posix(),
                *ends, str(delay_s), str(jitter_s), str(loss)]  # fmt: skip
        env = dict(os.environ, PYTHONPATH=str(REPO))
        self.proc = subprocess.Popen(argv, cwd=REPO, env=env)
        if not wait_for_tcp(f"tcp/{listen[0]}:{listen[1]}", 10.0):
            self.close()
            raise RuntimeError("the delay proxy did not start")
        self.chunks = self.lost = 0

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.stats_file.exists():
            import json

            stats = json.loads(self.stats_file.read_text())
            self.chunks, self.lost = stats["chunks"], stats["lost"]


def _proxy_main(argv: list[str]) -> None:
    import json

    stats_file, listen, target, delay_s, jitter_s, loss = argv
    host, _, port = listen.rpartition(":")
    thost, _, tport = target.rpartition(":")
    proxy = DelayProxy((host, int(port)), (thost, int(tport)), float(delay_s), float(jitter_s), float(loss))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    while not stop.wait(0.5):
        pass
    Path(stats_file).write_text(json.dumps({"chunks": proxy.chunks, "lost": proxy.lost}))
    proxy.close()


if __name__ == "__main__":
    _proxy_main(sys.argv[1:])

"""The shell side of a telemetry source: UDP sockets and a thread that stamps each datagram on
arrival. The core only drains what arrived (:meth:`UdpReceiver.drain`); tests give it a fake."""

from __future__ import annotations

import collections
import selectors
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol


@dataclass(frozen=True)
class Datagram:
    data: bytes
    host: str  # the sender's address
    port: int  # the sender's port
    arrival_ns: int  # monotonic, the core's clock


class Receiver(Protocol):
    def open(self) -> None: ...
    def drain(self) -> list[Datagram]: ...
    def close(self) -> None: ...
    def detail(self) -> dict[str, object]: ...


MAX_WAITING = 65536  # datagrams held between two steps; beyond that the oldest go (counted)


class UdpReceiver:
    """Listens on ``bind`` at each of ``ports``; one thread, stamps with ``now_ns`` on arrival."""

    def __init__(self, bind: str, ports: tuple[int, ...], now_ns: Callable[[], int]) -> None:
        self.bind = bind
        self.ports = tuple(dict.fromkeys(ports))
        self._now_ns = now_ns
        self._socks: list[socket.socket] = []
        self._queue: collections.deque[Datagram] = collections.deque()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.overflow = 0
        self.bound: tuple[int, ...] = ()

    def open(self) -> None:
        family = socket.AF_INET6 if ":" in self.bind else socket.AF_INET
        for port in self.ports:
            s = socket.socket(family, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            s.bind((self.bind, port))
            s.setblocking(False)
            self._socks.append(s)
        self.bound = tuple(s.getsockname()[1] for s in self._socks)
        self._thread = threading.Thread(target=self._run, name="telemetry-udp", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        for s in self._socks:
            sel.register(s, selectors.EVENT_READ)
        while not self._stop.is_set():
            for key, _ in sel.select(timeout=0.1):
                sock = key.fileobj
                assert isinstance(sock, socket.socket)
                while True:
                    try:
                        data, addr = sock.recvfrom(65535)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        break  # e.g. ICMP port unreachable reported on the socket; keep listening
                    item = Datagram(data, str(addr[0]), int(addr[1]), self._now_ns())
                    with self._lock:
                        if len(self._queue) >= MAX_WAITING:
                            self._queue.popleft()
                            self.overflow += 1
                        self._queue.append(item)
        sel.close()

    def drain(self) -> list[Datagram]:
        with self._lock:
            items = list(self._queue)
            self._queue.clear()
        return items

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
        for s in self._socks:
            s.close()
        self._socks = []

    def detail(self) -> dict[str, object]:
        return {"bind": self.bind, "ports": list(self.bound or self.ports), "overflow": self.overflow}

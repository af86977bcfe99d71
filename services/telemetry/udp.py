"""The shell side of a telemetry source: UDP sockets, read when the core steps, each datagram
stamped with the time the kernel received it. The core only drains what arrived
(:meth:`UdpReceiver.drain`); tests give it a fake.

Why the kernel's stamp and no reader thread: the core ends a stream after ``silence_timeout_s``
without a packet. A process starved of CPU for longer than that (a loaded host) would otherwise
wake to an empty queue while packets wait in the socket, declare a silence that never happened
and restart the ordering, so a late packet would be taken. Reading the socket dry in
:meth:`drain` and stamping each datagram with its kernel arrival time (``SO_TIMESTAMPNS``) makes
every decision on when packets really arrived. Datagrams the kernel dropped because the socket
buffer was full (``SO_RXQ_OVFL``) are counted as ``overflow``. (Linux turns arrival stamping on
a moment after the first socket on the host asks for it; a datagram before then carries the time
it was read, as everywhere without these options.)
"""

from __future__ import annotations

import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

# Linux socket options Python does not name (asm-generic values; the same on x86-64 and arm64).
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
_TIMESPEC = struct.Struct("@ll")  # struct timespec: tv_sec, tv_nsec (native longs)
_DROPS = struct.Struct("@I")  # u32: datagrams dropped on this socket so far
_ANCILLARY = socket.CMSG_SPACE(_TIMESPEC.size) + socket.CMSG_SPACE(_DROPS.size)
MAX_PER_DRAIN = 65536  # datagrams read in one drain at most (a flood cannot hold the step forever)


@dataclass(frozen=True)
class Datagram:
    data: bytes
    host: str  # the sender's address
    port: int  # the sender's port
    arrival_ns: int  # the core's clock (monotonic): when the kernel received it


class Receiver(Protocol):
    def open(self) -> None: ...
    def drain(self) -> list[Datagram]: ...
    def close(self) -> None: ...
    def detail(self) -> dict[str, object]: ...


class UdpReceiver:
    """Listens on ``bind`` at each of ``ports``; :meth:`drain` reads every socket until empty."""

    def __init__(self, bind: str, ports: tuple[int, ...], now_ns: Callable[[], int]) -> None:
        self.bind = bind
        self.ports = tuple(dict.fromkeys(ports))
        self._now_ns = now_ns
        self._socks: list[socket.socket] = []
        self._drops: dict[int, int] = {}  # socket fd -> the kernel's drop counter
        self.kernel_stamps = False
        self._since_ns = 0  # when the previous drain began: nothing read now arrived before it (0: no bound yet)
        self.bound: tuple[int, ...] = ()

    @property
    def overflow(self) -> int:
        return sum(self._drops.values())

    def open(self) -> None:
        family = socket.AF_INET6 if ":" in self.bind else socket.AF_INET
        stamps = True
        for port in self.ports:
            s = socket.socket(family, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            try:
                s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                s.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
            except OSError:
                stamps = False  # not Linux: stamped when read instead
            s.bind((self.bind, port))
            s.setblocking(False)
            self._socks.append(s)
        self.kernel_stamps = stamps
        self.bound = tuple(s.getsockname()[1] for s in self._socks)

    def drain(self) -> list[Datagram]:
        items: list[Datagram] = []
        since, self._since_ns = self._since_ns, self._now_ns()
        for sock in self._socks:
            while len(items) < MAX_PER_DRAIN:
                try:
                    data, ancillary, _flags, addr = sock.recvmsg(65535, _ANCILLARY)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break  # e.g. ICMP port unreachable reported on the socket; keep listening
                items.append(Datagram(data, str(addr[0]), int(addr[1]), self._arrival_ns(sock, ancillary, since)))
        if len(self._socks) > 1:
            items.sort(key=lambda d: d.arrival_ns)  # two ports (BeamNG): merged by arrival
        return items

    def _arrival_ns(self, sock: socket.socket, ancillary: list[tuple[int, int, bytes]], since_ns: int) -> int:
        now = self._now_ns()
        arrival = now
        for level, kind, data in ancillary:
            if level != socket.SOL_SOCKET:
                continue
            if kind == SO_RXQ_OVFL and len(data) >= _DROPS.size:
                self._drops[sock.fileno()] = _DROPS.unpack_from(data)[0]
            elif kind == SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
                sec, nsec = _TIMESPEC.unpack_from(data)
                # The kernel's clock is the wall clock: carry its age over to the core's clock,
                # bounded by the previous drain (a wall-clock step cannot make it older than that).
                age = time.time_ns() - (sec * 1_000_000_000 + nsec)
                arrival = min(now, max(since_ns, now - age))
        return arrival

    def close(self) -> None:
        for s in self._socks:
            s.close()
        self._socks = []

    def detail(self) -> dict[str, object]:
        return {
            "bind": self.bind,
            "ports": list(self.bound or self.ports),
            "overflow": self.overflow,
            "kernel_stamps": self.kernel_stamps,
        }

"""The UDP shell on real loopback sockets: every datagram stamped with the kernel's arrival
time however late the core drains (a starved process must not see a silence that never was),
and datagrams the kernel dropped for a full socket buffer counted."""

from __future__ import annotations

import socket
import time

from drivesim.common.runtime import wait_until
from drivesim.services.telemetry.udp import UdpReceiver

MS = 1_000_000


def receiver() -> UdpReceiver:
    r = UdpReceiver("127.0.0.1", (0,), time.monotonic_ns)
    r.open()
    return r


def stamps_live(r: UdpReceiver) -> bool:
    """Whether the kernel stamps on arrival yet: it switches stamping on a moment after the first
    socket asks (deferred work); until then a datagram carries the time it was read."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(b"probe", ("127.0.0.1", r.bound[0]))
    sent = time.monotonic_ns()
    while time.monotonic_ns() - sent < 20 * MS:
        time.sleep(0.005)
    items = r.drain()
    return len(items) == 1 and items[0].arrival_ns < sent + 10 * MS


def test_a_late_drain_keeps_the_kernel_arrival_times() -> None:
    r = receiver()
    try:
        assert wait_until(lambda: stamps_live(r), 10.0), "the kernel never stamped a datagram on arrival"
        sent = []
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for i in range(5):
                before = time.monotonic_ns()
                s.sendto(b"packet %d" % i, ("127.0.0.1", r.bound[0]))
                sent.append((before, time.monotonic_ns()))
        time.sleep(0.3)  # the process starved: it reads its socket only now
        drained_at = time.monotonic_ns()
        items = r.drain()
        assert [d.data for d in items] == [b"packet %d" % i for i in range(5)]
        assert r.kernel_stamps
        for d, (before, after) in zip(items, sent, strict=True):
            # Stamped when it came in, not when read (the two clocks are read a moment apart: 5 ms slack).
            assert before - 5 * MS <= d.arrival_ns <= after + 5 * MS < drained_at, (d.arrival_ns, before, after)
        assert r.drain() == []
    finally:
        r.close()


def test_datagrams_the_kernel_dropped_are_counted() -> None:
    r = receiver()
    try:
        r._socks[0].setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # room for a few only
        n = 300
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for _ in range(n):
                s.sendto(bytes(1000), ("127.0.0.1", r.bound[0]))
            items = r.drain()
            # The kernel reports its drop count with the datagrams queued after the drops.
            s.sendto(b"after", ("127.0.0.1", r.bound[0]))
            after = r.drain()
        assert 0 < len(items) < n and [d.data for d in after] == [b"after"]
        assert len(items) + r.overflow == n
        assert r.detail()["overflow"] == r.overflow
    finally:
        r.close()

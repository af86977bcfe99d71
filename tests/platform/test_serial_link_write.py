"""Serial writes on a real pseudo-terminal: a stalled process is not a faulty link, a device
that stops draining is."""

from __future__ import annotations

import itertools
import os
import pty
import tty

import pytest
import serial

from drivesim.services.platform import smc3
from drivesim.services.platform.serial_link import LinkFaultReason, SerialLink


def _pty() -> tuple[int, str]:
    master, slave = pty.openpty()
    tty.setraw(slave)
    name = os.ttyname(slave)
    os.close(slave)
    return master, name


def test_a_complete_write_is_not_a_timeout_even_if_the_process_was_descheduled(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    master, name = _pty()
    try:
        # Every clock reading is a second later, as if the scheduler left us out that long
        # around each call — for our clock and for pyserial's own write timeout alike.
        ticks = itertools.count()

        def jumping() -> float:
            return float(next(ticks))

        monkeypatch.setattr(serial.serialutil.Timeout, "TIME", jumping)
        link = SerialLink(name, write_timeout_s=0.05, clock=jumping)
        assert link.open()
        frame = smc3.encode_targets([("A", 512), ("B", 520), ("C", 500)])
        for _ in range(20):
            assert link.write(frame), link.fault
            os.read(master, 4096)
        assert link.fault is None and link.bytes_written == 20 * len(frame)
    finally:
        os.close(master)


def test_a_device_that_stops_draining_faults_with_write_timeout() -> None:
    master, name = _pty()
    try:
        link = SerialLink(name, write_timeout_s=0.05)
        assert link.open()
        frame = smc3.encode_targets([("A", 512), ("B", 512), ("C", 512)])
        # Nobody reads the other end: the pty's buffer fills and the write must give up.
        for _ in range(100_000):
            if not link.write(frame):
                break
        assert link.fault is not None and link.fault.reason is LinkFaultReason.WRITE_TIMEOUT
        assert not link.is_open
    finally:
        os.close(master)

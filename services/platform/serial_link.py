"""Thin pyserial wrapper for the SMC3 link: 500000 8N1, short timeouts, reconnect, fault state.

Public methods never raise for link problems: they return a result and set :attr:`fault`
(reason + detail). A fault here must become a latched FAULT in the core; reconnecting only
restores the byte path, never motion (that needs reset and re-arm).

Opening the port with DTR rising resets an Arduino UNO: after its bootloader the stock firmware
drives every motor to mid-travel at full power. What software can do about it is done here: DTR
and RTS are asked low before the open (pyserial applies them right after it; Linux raises both
during open() itself, so a stock UNO still resets on the first open), and HUPCL is cleared once
open, so DTR stays up when this process ends — even by kill -9 — and the next open makes no
edge. The hardware fix (a capacitor or resistor on the UNO's reset line, or a parking firmware)
is in docs/platform.md. Who may open the port, and when, is the service's decision: this class
never reopens by itself (:meth:`reconnect` is an explicit call).
"""

from __future__ import annotations

import contextlib
import enum
import os
import select
import termios
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import serial

from drivesim.services.platform.smc3 import BAUDRATE


class LinkFaultReason(enum.Enum):
    NOT_OPEN = "not_open"
    OPEN_FAILED = "open_failed"  # path missing, permission, busy (exclusive lock)
    PORT_GONE = "port_gone"  # device vanished under us (EIO, unplug)
    EOF = "eof"  # "device reports readiness to read but returned no data"
    READ_ERROR = "read_error"
    WRITE_ERROR = "write_error"
    WRITE_TIMEOUT = "write_timeout"


@dataclass(frozen=True, slots=True)
class LinkFault:
    reason: LinkFaultReason
    detail: str
    time_s: float


def _classify(exc: BaseException, reading: bool) -> LinkFaultReason:
    text = str(exc)
    if isinstance(exc, serial.SerialTimeoutException):
        return LinkFaultReason.WRITE_TIMEOUT
    if "returned no data" in text:
        return LinkFaultReason.EOF
    if "Errno 5" in text or "Input/output error" in text or "No such" in text or "Errno 9" in text:
        return LinkFaultReason.PORT_GONE
    return LinkFaultReason.READ_ERROR if reading else LinkFaultReason.WRITE_ERROR


class SerialLink:
    """One serial port. ``open``/``write``/``read``/``reconnect`` report problems via :attr:`fault`."""

    def __init__(
        self,
        path: str,
        *,
        baudrate: int = BAUDRATE,
        timeout_s: float = 0.002,
        write_timeout_s: float = 0.05,
        reconnect_interval_s: float = 0.5,
        clock: Callable[[], float] = time.monotonic,
        serial_factory: Callable[..., Any] = serial.Serial,
    ) -> None:
        self.path = path
        self.baudrate = baudrate
        self.timeout_s = timeout_s
        self.write_timeout_s = write_timeout_s
        self.reconnect_interval_s = reconnect_interval_s
        self._clock = clock
        self._factory = serial_factory
        self._port: Any = None
        self._next_attempt = 0.0
        self.fault: LinkFault | None = LinkFault(LinkFaultReason.NOT_OPEN, "never opened", clock())
        self.faults_seen = 0
        self.bytes_written = 0
        self.bytes_read = 0
        self.opens = 0
        self.hupcl_cleared = False

    @property
    def is_open(self) -> bool:
        return self._port is not None and self.fault is None

    def open(self) -> bool:
        """Try to open now. True on success; otherwise :attr:`fault` says why."""
        self._close_port()
        self._next_attempt = self._clock() + self.reconnect_interval_s
        try:
            port = self._factory(
                None,  # not opened yet: DTR and RTS are set first
                self.baudrate,
                bytesize=serial.EIGHTBITS,
                parity=serial.PARITY_NONE,
                stopbits=serial.STOPBITS_ONE,
                timeout=self.timeout_s,
                write_timeout=self.write_timeout_s,
                exclusive=True,  # a second process on the same port would interleave frames
            )
            port.port = self.path
            port.dtr = False
            port.rts = False
            port.open()
            self._port = port
        except (serial.SerialException, OSError, ValueError) as exc:
            self._port = None
            self._set_fault(LinkFaultReason.OPEN_FAILED, exc)
            return False
        self.hupcl_cleared = _clear_hupcl(getattr(self._port, "fd", None))
        self.fault = None
        self.opens += 1
        return True

    def reconnect(self) -> bool:
        """Rate-limited re-open after a fault (an operator's decision, never automatic). True when open."""
        if self.is_open:
            return True
        if self._clock() < self._next_attempt:
            return False
        return self.open()

    def close(self) -> None:
        self._close_port()
        self.fault = LinkFault(LinkFaultReason.NOT_OPEN, "closed", self._clock())

    def write(self, data: bytes) -> bool:
        """Write whole frames in one call. False (and :attr:`fault` set) if it did not all go out."""
        if not self.is_open:
            return False
        fd = getattr(self._port, "fd", None)
        try:
            written = self._write_fd(fd, data) if isinstance(fd, int) else self._port.write(data)
        except (serial.SerialException, OSError) as exc:
            self._set_fault(_classify(exc, reading=False), exc)
            self._close_port()
            return False
        if written is not None and written != len(data):
            self._set_fault(LinkFaultReason.WRITE_TIMEOUT, f"wrote {written} of {len(data)} bytes")
            self._close_port()
            return False
        self.bytes_written += len(data)
        return True

    def _write_fd(self, fd: int, data: bytes) -> int:
        """Write on the (non-blocking) descriptor, waiting only while bytes are still to go.

        pyserial's own write checks its timeout after every write, even a complete one, so a
        process descheduled for longer than the timeout got a "Write timeout" for bytes that
        had gone out — a false serial fault on a loaded machine. Here the timeout bounds only
        the wait for a device that does not drain.
        """
        view = memoryview(data)
        deadline = self._clock() + self.write_timeout_s
        while view:
            try:
                n = os.write(fd, view)
            except BlockingIOError:
                n = 0
            view = view[n:]
            if not view:
                break
            left = deadline - self._clock()
            if left <= 0 or not select.select([], [fd], [], left)[1]:
                break
        return len(data) - len(view)

    def read(self, max_bytes: int = 4096) -> bytes:
        """Whatever arrived (waits at most ``timeout_s``). b"" on nothing or on a fault."""
        if not self.is_open:
            return b""
        try:
            waiting = self._port.in_waiting
            data = self._port.read(min(max_bytes, waiting) if waiting else 1)
            if data and waiting == 0:
                more = self._port.in_waiting
                if more:
                    data += self._port.read(min(max_bytes - 1, more))
        except (serial.SerialException, OSError) as exc:
            self._set_fault(_classify(exc, reading=True), exc)
            self._close_port()
            return b""
        self.bytes_read += len(data)
        return bytes(data)

    def _set_fault(self, reason: LinkFaultReason, exc: BaseException | str) -> None:
        self.fault = LinkFault(reason, str(exc), self._clock())
        self.faults_seen += 1

    def _close_port(self) -> None:
        if self._port is not None:
            with contextlib.suppress(Exception):
                self._port.close()
        self._port = None


def _clear_hupcl(fd: object) -> bool:
    """Keep DTR up when the port closes (so the next open does not reset an UNO). True if done."""
    if not isinstance(fd, int):
        return False
    try:
        attrs = termios.tcgetattr(fd)
        attrs[2] &= ~termios.HUPCL
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
    except (termios.error, OSError):
        return False
    return True

"""Clocks: the wall/monotonic clock services run on, a manual clock for tests and lockstep
replay, and a deadline-based rate keeper.

Services never call ``time`` directly; they are handed a :class:`Clock`, so a test or a replay
can drive the same code with a :class:`ManualClock`.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Protocol

_PR_SET_TIMERSLACK = 29


def tighten_timer_slack() -> bool:
    """Ask Linux for 1 ns of timer slack for this thread and every thread it starts afterwards.

    The default 50 µs slack lets the kernel fire each timed wait up to 50 µs late, to batch
    wake-ups: measured here, a 1 ms wait overshot by 100 µs at the median with it, 48 µs without.
    A frame loop and a write waiting for its slot pay that on every frame. Call it before
    opening the bus so Zenoh's threads inherit it. False where it is unavailable (not Linux).
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        return int(ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


def use_realtime_priority(priority: int) -> str:
    """Run the calling thread FIFO at ``priority``, the process's other threads one below it, and
    every thread started later as its starting thread.

    For the services on the frame path (physics, cueing, the platform): at the normal priority a
    frame waits whenever the scheduler gives its core to anything else on the machine. Every
    thread already running (Zenoh's, numpy's) is moved, and threads started afterwards inherit
    it; so does a process it starts (SCHED_RESET_ON_FORK is not used: Linux applies it to new
    threads as well, which would then run at the normal priority). Linux keeps 5 % of each
    core for normal tasks even if a real-time one never sleeps. Returns "" when applied,
    otherwise why not.
    """
    if priority <= 0:
        return "not asked for"
    if not hasattr(os, "sched_setscheduler"):
        return "no real-time scheduling on this system"
    try:
        # Threads already running (numpy's BLAS pool, Zenoh's receive and callback threads, the
        # background publishers) one step below the calling thread: whatever untrusted input
        # arrives — a flood of junk decoded in Zenoh's threads — cannot keep the loop that calls
        # this (the platform's watchdog and serial writes) from running.
        me = threading.get_native_id()
        below = max(1, priority - 1)
        for tid in os.listdir("/proc/self/task") if os.path.isdir("/proc/self/task") else ():
            if int(tid) != me:
                with contextlib.suppress(ProcessLookupError):
                    os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(below))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        return (
            "not permitted for this user (run as root, set LimitRTPRIO= in the systemd unit, "
            "or give the user an rtprio limit in /etc/security/limits.conf)"
        )
    except OSError as exc:
        return f"refused by the system: {exc}"
    return ""


class Clock(Protocol):
    def now_ns(self) -> int:
        """Monotonic time, ns (for deadlines and intervals)."""
        ...

    def wall_ns(self) -> int:
        """Wall clock, ns since the Unix epoch (for message stamps)."""
        ...

    def sleep_until(self, deadline_ns: int) -> None:
        """Return at (not before) monotonic time ``deadline_ns``."""
        ...


class SystemClock:
    """The real clocks. ``sleep_until`` sleeps, then waits out the last ``spin_ns`` actively,
    because ``time.sleep`` overshoots by tens of microseconds on a loaded machine."""

    def __init__(self, spin_ns: int = 0) -> None:
        self.spin_ns = spin_ns

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def wall_ns(self) -> int:
        return time.time_ns()

    def sleep_until(self, deadline_ns: int) -> None:
        remaining = deadline_ns - time.monotonic_ns()
        if remaining > self.spin_ns:
            time.sleep((remaining - self.spin_ns) / 1e9)
        while time.monotonic_ns() < deadline_ns:
            pass


class ManualClock:
    """A clock that moves only when told to. ``sleep_until`` jumps to the deadline, so a loop
    driven by it runs as fast as possible with the same schedule (lockstep)."""

    def __init__(self, start_ns: int = 0, wall_offset_ns: int = 1_700_000_000_000_000_000) -> None:
        self._now = start_ns
        self._wall_offset = wall_offset_ns
        self._lock = threading.Lock()

    def now_ns(self) -> int:
        return self._now

    def wall_ns(self) -> int:
        return self._now + self._wall_offset

    def advance(self, dt_ns: int) -> None:
        if dt_ns < 0:
            raise ValueError("a manual clock cannot go back")
        with self._lock:
            self._now += dt_ns

    def set(self, now_ns: int) -> None:
        with self._lock:
            if now_ns < self._now:
                raise ValueError("a manual clock cannot go back")
            self._now = now_ns

    def sleep_until(self, deadline_ns: int) -> None:
        with self._lock:
            self._now = max(self._now, deadline_ns)


@dataclass
class Tick:
    """One scheduled frame as the rate keeper saw it."""

    index: int  # frame number since start, counting skipped ones
    deadline_ns: int  # when it was due
    started_ns: int  # when the caller got it
    missed: int  # frames skipped just before this one

    @property
    def late_ns(self) -> int:
        return self.started_ns - self.deadline_ns


@dataclass
class RateKeeper:
    """Deadline scheduling on an absolute grid: frame k is due at ``start + k * period``.

    Sleeping to absolute deadlines means no drift accumulates. A frame that starts more than one
    period late skips the frames it missed (they are counted, not run back to back), so a
    stall never turns into a burst.
    """

    rate_hz: float
    clock: Clock | None  # None: the caller waits elsewhere and only calls take()
    start_ns: int | None = None
    frames: int = 0
    missed_total: int = 0
    late_max_ns: int = 0
    _next_index: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        if not (0 < self.rate_hz <= 100_000):
            raise ValueError(f"rate {self.rate_hz} Hz out of range")
        self.period_ns = round(1e9 / self.rate_hz)

    def deadline_ns(self, index: int) -> int:
        assert self.start_ns is not None
        return self.start_ns + index * self.period_ns

    def next_deadline_ns(self) -> int:
        if self.start_ns is None:
            if self.clock is None:
                raise ValueError("a rate keeper without a clock needs start_ns")
            self.start_ns = self.clock.now_ns()
        return self.deadline_ns(self._next_index)

    def wait(self) -> Tick:
        """Sleep until the next frame is due and return it."""
        if self.clock is None:
            raise ValueError("wait() needs a clock; use take(now_ns)")
        self.clock.sleep_until(self.next_deadline_ns())
        return self.take(self.clock.now_ns())

    def take(self, now_ns: int) -> Tick:
        """Claim the frame due at or before ``now_ns`` (for loops that wait elsewhere)."""
        if self.start_ns is None:
            self.start_ns = now_ns
        index = self._next_index
        behind = (now_ns - self.deadline_ns(index)) // self.period_ns
        missed = max(0, int(behind))
        index += missed
        tick = Tick(index, self.deadline_ns(index), now_ns, missed)
        self._next_index = index + 1
        self.frames += 1
        self.missed_total += missed
        self.late_max_ns = max(self.late_max_ns, tick.late_ns)
        return tick

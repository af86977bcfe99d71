"""When the supervisor says whether the seat should be moving (R13, the panda pattern).

The experiment service is the rig's supervisor: it knows whether a session runs and whether its
step wants the seat armed (``hold`` or ``drive``; a questionnaire, a break or the end park it).
It says so on ``experiment/<instance>/engaged`` ten times a second, on its own grid, and at once
when the answer changes (the grid restarts there): so "engaged" reaches the platform before the
``arm`` the engine asks for in the same step, and a platform that checks the heartbeat parks a
seat that moves while it says "not engaged" for three heartbeats, or while it is absent.

Pure: the time comes in, whether a heartbeat is due goes out.
"""

from __future__ import annotations

from drivesim.common.clock import RateKeeper

ENGAGE_PERIOD_NS = 100_000_000  # 10 Hz


class EngageBeacon:
    """The heartbeat's schedule: every ``period_ns`` on an absolute grid (the rate keeper's: a
    stalled loop skips the beats it missed, never makes them up at once), and at once on a
    change, from which a new grid starts."""

    def __init__(self, period_ns: int = ENGAGE_PERIOD_NS) -> None:
        if period_ns <= 0:
            raise ValueError("the heartbeat period must be > 0")
        self.period_ns = period_ns
        self._grid: RateKeeper | None = None  # None: no beat sent yet
        self.engaged: bool | None = None  # what the last beat said

    @property
    def next_ns(self) -> int | None:
        """The next beat on the grid (None: none sent yet)."""
        return self._grid.next_deadline_ns() if self._grid is not None else None

    def due(self, now_ns: int, engaged: bool) -> bool:
        """Whether a heartbeat saying ``engaged`` goes out now (it is then counted as sent)."""
        changed = engaged is not self.engaged
        nxt = self.next_ns
        if not changed and nxt is not None and now_ns < nxt:
            return False
        self.engaged = engaged
        if changed or self._grid is None:
            self._grid = RateKeeper(1e9 / self.period_ns, None, start_ns=now_ns)  # a new grid from here
        self._grid.take(now_ns)
        return True

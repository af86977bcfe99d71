"""Which telemetry source feeds the rig, for the operator view: each ``telemetry`` instance's
status (source, packet rate, fields it lacks), asked once a second on a thread of its own while
a page is open — a status query can take its whole timeout, and the viewer's step never waits.
With the built-in physics there is no telemetry instance and nothing to show."""

from __future__ import annotations

import threading
from collections.abc import Callable

from drivesim.common.messages import Status

PERIOD_S = 1.0


def describe(st: Status) -> str:
    """One line: the instance and the summary its status gives (``telemetry/main: BeamNG Motion
    Sim + OutGauge · 99.8 packets/s · streaming · lacks steer_angle, …``)."""
    summary = st.detail.get("summary") or st.detail.get("source_title") or "?"
    return f"{st.service}/{st.instance}: {summary}"


class SourceWatch:
    """Polls ``ask`` (the status of every telemetry instance) every PERIOD_S while wanted."""

    def __init__(self, ask: Callable[[], list[Status]], period_s: float = PERIOD_S) -> None:
        self._ask = ask
        self._period_s = period_s
        self._lines: tuple[str, ...] = ()
        self._wanted = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.errors = 0

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="viewer-sources", daemon=True)
        self._thread.start()

    def want(self, on: bool) -> None:
        """Ask only while a page shows the answer; without one, forget the last."""
        if on:
            self._wanted.set()
        else:
            self._wanted.clear()
            self._lines = ()

    def lines(self) -> tuple[str, ...]:
        return self._lines

    def poll(self) -> None:
        """One round: every instance that answered, in name order."""
        try:
            statuses = self._ask()
        except Exception:  # a closed session at shutdown, or no router: nothing to show
            self.errors += 1
            statuses = []
        self._lines = tuple(describe(st) for st in sorted(statuses, key=lambda s: s.instance))

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self._wanted.wait(0.2):
                continue
            self.poll()
            self._stop.wait(self._period_s)

    def stop(self) -> None:
        self._stop.set()
        self._wanted.set()
        if self._thread is not None:
            self._thread.join(2.0)

"""What the motion platform actually does, as the experiment service hears it.

The engine knows what it *asked* of the platform (``hold``/``drive`` = armed, ``park``); the
platform may do otherwise on its own: its watchdog parks the seat when commands stop for 100 ms,
an operator may disarm or e-stop it elsewhere, a fault latches. :class:`SeatWatch` follows the
platform's ``platform/state`` (its mode) and ``platform/events`` (transitions with reason codes)
and says, for the console and ``experiment/state``, the seat's actual mode and, when the seat has
stopped moving while the protocol wants it armed, an alert for the operator.

Deliberately no auto-resume: nothing here (or in the engine) re-arms a seat the platform parked
by itself. A person is strapped in; the operator checks why and re-arms (``drivesim platform arm``).
"""

from __future__ import annotations

from dataclasses import dataclass

from drivesim.common.messages import PlatformEvent, PlatformMode, PlatformState

STALE_NS = 2_000_000_000  # no platform state or event for this long: the actual mode is unknown
ARMED_REQUESTS = ("hold", "drive")  # what the engine asks for with the seat armed
# Modes in which the seat does not follow the cueing: entered while the protocol wants it armed,
# the operator is told (SILENT: the platform restarted, or was reset after an e-stop or fault).
STOPPED = (PlatformMode.PARKING, PlatformMode.PARKED, PlatformMode.ESTOP, PlatformMode.FAULT, PlatformMode.SILENT)
MOVING = (PlatformMode.ARMING, PlatformMode.SOFT_START, PlatformMode.ACTIVE)


@dataclass
class _Alert:
    mode: PlatformMode
    reason: str


class SeatWatch:
    def __init__(self) -> None:
        self.mode: PlatformMode | None = None
        self.reason = ""  # reason of the last transition heard
        self._heard_ns: int | None = None
        self._alert: _Alert | None = None
        self._wanted_since_ns: int | None = None  # since when the protocol wants the seat armed

    def event(self, ev: PlatformEvent, requested: str, now_ns: int) -> None:
        """A mode transition; ``requested`` is what the protocol asks of the platform right now."""
        self.mode, self._heard_ns = ev.to_mode, now_ns
        if ev.from_mode is ev.to_mode:
            return  # not a transition (cueing_switch, cueing_lost): the mode and any alert stand
        if ev.to_mode in MOVING:
            self._alert = None  # re-armed (by the operator): moving again
            self.reason = ev.reason
            return
        if ev.to_mode is PlatformMode.PARKED and self._alert is not None and self._alert.mode is PlatformMode.PARKING:
            # Parking finished: keep why it started parking (e.g. the watchdog), not "park_done".
            self._alert = _Alert(PlatformMode.PARKED, self._alert.reason)
            return
        self.reason = ev.reason
        if ev.to_mode in STOPPED and (requested in ARMED_REQUESTS or self._alert is not None):
            self._alert = _Alert(ev.to_mode, ev.reason)

    def state(self, st: PlatformState, now_ns: int) -> None:
        """The platform's periodic state (newest only)."""
        self.mode, self._heard_ns = st.mode, now_ns
        if st.mode in MOVING:
            self._alert = None
        elif self._alert is not None and st.mode is not self._alert.mode and st.mode in STOPPED:
            self._alert = _Alert(st.mode, self._alert.reason)

    def view(self, requested: str, running: bool, now_ns: int) -> dict[str, str]:
        """``platform_mode`` ('' when nothing was heard lately), ``platform_reason``, ``platform_alert``."""
        fresh = self._heard_ns is not None and now_ns - self._heard_ns <= STALE_NS
        mode = self.mode.value if fresh and self.mode is not None else ""
        alert = ""
        if running and requested in ARMED_REQUESTS:
            if self._wanted_since_ns is None:
                self._wanted_since_ns = now_ns
            silent_ns = now_ns - max(self._heard_ns or 0, self._wanted_since_ns)
            if self._alert is not None:
                alert = alert_text(self._alert.mode, self._alert.reason)
            elif fresh and self.mode in (PlatformMode.ESTOP, PlatformMode.FAULT):
                # Latched before this session heard the transition: arming cannot have worked.
                alert = alert_text(self.mode, self.reason)
            elif not fresh and silent_ns > STALE_NS:
                # The platform died or its link is gone; the seat's firmware may hold the last pose.
                alert = (
                    f"NO WORD FROM THE PLATFORM for {silent_ns / 1e9:.0f} s — is it running? "
                    "(drivesim status platform; the seat may hold its last pose)"
                )
        else:
            self._alert = None  # the protocol parks the seat itself (or the session is over)
            self._wanted_since_ns = None
        reason = self._alert.reason if self._alert is not None else self.reason
        return {"platform_mode": mode, "platform_reason": reason if mode else "", "platform_alert": alert}


def alert_text(mode: PlatformMode, reason: str) -> str:
    why = reason or "no reason heard"
    if mode is PlatformMode.ESTOP:
        return f"SEAT E-STOPPED ({why}) — reset and re-arm to continue (drivesim platform reset, then arm)"
    if mode is PlatformMode.FAULT:
        return f"SEAT FAULT ({why}) — fix it, reset and re-arm to continue (drivesim platform reset, then arm)"
    if mode is PlatformMode.SILENT:
        return f"SEAT SILENT ({why}) — re-arm to continue (drivesim platform arm)"
    word = "PARKING" if mode is PlatformMode.PARKING else "PARKED"
    return f"SEAT {word} ({why}) — re-arm to continue (drivesim platform arm)"

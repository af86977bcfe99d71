"""Arming the platform from a test or a benchmark, the way an operator does."""

from __future__ import annotations

import time
from collections.abc import Callable

from drivesim.common.bus import Bus
from drivesim.common.messages import ControlRequest, PlatformMode

_REARMABLE = (PlatformMode.SILENT, PlatformMode.PARKED)
_LATCHED = (PlatformMode.FAULT, PlatformMode.ESTOP)


def arm_until_active(
    bus: Bus, timeout_s: float = 30.0, *, tick: Callable[[], None] | None = None, reset_latched: bool = False
) -> None:
    """Arm the platform and wait until it follows its commands (ACTIVE), or raise saying why not.

    Right after its port opens the platform refuses to arm until the firmware version and the
    motor feedback are in, and it needs a steady command stream for a second: so arm is asked
    again while the seat is still. ``tick`` runs at every poll (a caller that must keep the
    car driving puts its controls there); ``reset_latched`` resets a latched fault or e-stop
    first (benchmarks on a loaded machine; a test wants to see those instead).
    """
    state = bus.subscriber("platform_state", "latest")
    refusal = "no platform state arrived"
    quiet_until = 0.0  # after an accepted request, give the state time to show it
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if tick is not None:
                tick()
            item = state.latest()
            mode = item.msg.mode if item is not None else None
            now = time.monotonic()
            if mode is PlatformMode.ACTIVE:
                return
            if mode is not None and now >= quiet_until:
                if mode in _LATCHED and reset_latched:
                    refusal = _ask(bus, "reset") or f"reset from {mode.value}"
                    quiet_until = now + 0.5
                elif mode in _REARMABLE or mode in _LATCHED:
                    answer = _ask(bus, "arm")
                    refusal = answer or f"armed from {mode.value}, not active yet"
                    quiet_until = now + (0.0 if answer else 0.5)
                else:
                    refusal = f"still {mode.value}"
            time.sleep(0.05)
        raise RuntimeError(f"the platform did not become active within {timeout_s:g} s: {refusal}")
    finally:
        state.close()


def _ask(bus: Bus, op: str) -> str:
    """'' if the platform accepted ``op``, else what it said."""
    res = bus.query("control", ControlRequest(op=op, origin="test"), service="platform", instance="main")
    if not res.replies:
        return f"the platform did not answer {op}"
    reply = res.replies[0][1]
    return "" if reply.ok else reply.error

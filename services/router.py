"""The rig's Zenoh router, in its own process (`drivesim router`; `drivesim up` starts it).

A router runs inside a Python process (no `zenohd` needed). It listens on the rig's router
endpoint, routes between services, stamps samples, and answers its own status query.
"""

from __future__ import annotations

import logging
import threading

from drivesim.common.bus import Bus
from drivesim.common.clock import SystemClock
from drivesim.common.config import RigConfig
from drivesim.common.runtime import Core, ServiceShell, install_stop_signals

log = logging.getLogger("drivesim.router")


class RouterCore(Core):
    """Nothing to compute: the shell gives the router a liveliness token, status and params."""

    service = "router"


def run_router(cfg: RigConfig, listen: list[str] | None = None) -> int:
    stop = threading.Event()
    install_stop_signals(stop.set)
    endpoints = listen or [cfg.zenoh.router]
    with Bus.open(cfg, "router", listen=endpoints) as bus:
        log.info("router for rig %s listening on %s", cfg.rig, ", ".join(endpoints))
        shell = ServiceShell(RouterCore(RouterCore.params_type(), "main"), bus, SystemClock())
        worker = threading.Thread(target=shell.run, name="router-shell", daemon=True)
        worker.start()
        while not stop.wait(0.5):
            pass
        shell.request_stop()
        worker.join(timeout=1.0)
    return 0

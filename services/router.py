"""The rig's Zenoh router, in its own process (`drivesim router`; `drivesim up` starts it).

A router runs inside a Python process (no `zenohd` needed). It listens on the rig's router
endpoint, routes between services, stamps samples, and answers its own status query.
"""

from __future__ import annotations

import logging
import threading

from drivesim.common.bus import Bus
from drivesim.common.clock import SystemClock
from drivesim.common.config import RigConfig, check_link_security, is_loopback
from drivesim.common.runtime import Core, ServiceShell, install_stop_signals
from drivesim.common.security import ROUTER, grants, zenoh_acl

log = logging.getLogger("drivesim.router")


class RouterCore(Core):
    """Nothing to compute: the shell gives the router a liveliness token, status and params."""

    service = "router"


def run_router(cfg: RigConfig, listen: list[str] | None = None) -> int:
    stop = threading.Event()
    install_stop_signals(stop.set)
    from drivesim.services.registry import SERVICES

    endpoints = listen or [cfg.zenoh.router]
    for endpoint in endpoints:
        check_link_security(cfg.zenoh, endpoint, "--listen")
    acl = zenoh_acl(grants(cfg.rig, SERVICES)) if cfg.zenoh.secure else None
    with Bus.open(cfg, "router", listen=endpoints, identity=ROUTER, acl=acl) as bus:
        log.info("router for rig %s listening on %s", cfg.rig, ", ".join(endpoints))
        if cfg.zenoh.secure:
            log.info("security on: mutual TLS (certificates in %s), access control deny by default", cfg.zenoh.certs)
        elif all(is_loopback(e) for e in endpoints):
            log.info("security off: loopback only, open to every process on this machine")
        shell = ServiceShell(RouterCore(RouterCore.params_type(), "main"), bus, SystemClock())
        worker = threading.Thread(target=shell.run, name="router-shell", daemon=True)
        worker.start()
        while not stop.wait(0.5):
            pass
        shell.request_stop()
        worker.join(timeout=1.0)
    return 0

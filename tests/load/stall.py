"""Stall one service of a running rig: SIGSTOP it for a while, then SIGCONT (R25: a stalled recorder).

    python -m tests.load.stall --rig NAME --router tcp/127.0.0.1:7447 --service recorder \
        [--instance main] [--before-s 5] [--stall-s 10] [--after-s 5]

Finds the process by its status reply (``pid``), which must be on this machine; prints the
monotonic clock (CLOCK_MONOTONIC, shared by every process here) at the stop and at the
continue, so a watcher can tell the writes made during the stall from the others.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time

from drivesim.common.bus import Bus
from drivesim.common.config import RigConfig, is_loopback


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rig", default="default")
    p.add_argument("--router", default="tcp/127.0.0.1:7447", help="the rig's router (loopback only)")
    p.add_argument("--service", default="recorder")
    p.add_argument("--instance", default="main")
    p.add_argument("--before-s", type=float, default=5.0, help="wait before the stall (the baseline)")
    p.add_argument("--stall-s", type=float, default=10.0)
    p.add_argument("--after-s", type=float, default=5.0)
    args = p.parse_args(argv)
    if not is_loopback(args.router):
        raise SystemExit(f"{args.router}: only a service on this machine can be stopped")
    with Bus.open(RigConfig().with_overrides(rig=args.rig, router=args.router), "client") as bus:
        replies = bus.query("status", service=args.service, instance=args.instance, timeout_s=5.0).replies
        if not replies:
            raise SystemExit(f"{args.service}/{args.instance} does not answer")
        pid = int(replies[0][1].pid)
    time.sleep(args.before_s)
    stop = time.monotonic()
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(args.stall_s)
    finally:
        os.kill(pid, signal.SIGCONT)
    cont = time.monotonic()
    time.sleep(args.after_s)
    print(f"stall: {args.service}/{args.instance} pid {pid} stopped at {stop:.6f} continued at {cont:.6f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

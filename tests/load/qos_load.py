"""Zenoh QoS under a saturating BLOCK publisher (R21): the setpoints' latency beside bulk traffic.

Two roles, each its own process on the rig's router (loopback only):

    python -m tests.load.qos_load setpoints --router R --rig G --seconds S
        puts a setpoint-sized payload on ``cueing/qos-probe/command`` at the frame rate with the
        registry's setpoint QoS; the payload starts with the wall clock at the put (ns).
    python -m tests.load.qos_load saturate --router R --rig G --priority P --seconds S
        puts 64 KiB payloads on ``recorder/qos-bulk`` as fast as it can, congestion BLOCK, at
        Zenoh priority ``P``: the bulk a recorder or a camera stream may put on a rig.

The watcher (the test) subscribes to both on one session, as a box that receives setpoints and
some bulk over one link does, so the bulk fills the very link the setpoints need.
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
import time

import zenoh

from drivesim.common.bus import publisher_qos
from drivesim.common.config import is_loopback
from drivesim.common.topics import FRAME_RATE_HZ, ROOT, topic

SETPOINT_KEY = "cueing/qos-probe/command"
BULK_KEY = "recorder/qos-bulk"
SETPOINT_BYTES = 96  # about a msgpack PlatformCommand
BULK_BYTES = 64 * 1024
STAMP = struct.Struct("<q")


def key(rig: str, suffix: str) -> str:
    return f"{ROOT}/{rig}/{suffix}"


def session(router: str) -> zenoh.Session:
    if not is_loopback(router):
        raise SystemExit(f"{router}: this load only ever targets this machine (loopback)")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([router]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def setpoints(router: str, rig: str, seconds: float) -> int:
    """Put a stamped setpoint every frame period, on an absolute grid; returns how many."""
    sent = 0
    with session(router) as s:
        pub = s.declare_publisher(key(rig, SETPOINT_KEY), **publisher_qos(topic("platform_command")))
        period = 1.0 / FRAME_RATE_HZ
        start = time.monotonic()
        pad = bytes(SETPOINT_BYTES - STAMP.size)
        while (k := sent) * period < seconds:
            time.sleep(max(0.0, start + k * period - time.monotonic()))
            pub.put(STAMP.pack(time.time_ns()) + pad)
            sent += 1
    return sent


def saturate(router: str, rig: str, priority: str, seconds: float) -> int:
    """Put bulk payloads with congestion BLOCK at ``priority`` as fast as the link takes them."""
    sent = 0
    with session(router) as s:
        pub = s.declare_publisher(
            key(rig, BULK_KEY),
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=getattr(zenoh.Priority, priority),
            express=False,
        )
        payload = bytes(BULK_BYTES)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            pub.put(payload)
            sent += 1
    return sent


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("role", choices=("setpoints", "saturate"))
    p.add_argument("--router", required=True, help="the rig's router (loopback only)")
    p.add_argument("--rig", required=True)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--priority", default="DATA_LOW", help="saturate: Zenoh priority name (default DATA_LOW)")
    args = p.parse_args(argv)
    if args.role == "setpoints":
        n = setpoints(args.router, args.rig, args.seconds)
    else:
        n = saturate(args.router, args.rig, args.priority, args.seconds)
    print(f"{args.role}: {n} puts in {args.seconds:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

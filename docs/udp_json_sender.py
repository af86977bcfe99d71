"""A reference sender for drivesim's generic UDP JSON telemetry (docs/sources.md).

Port this loop to your engine (Unity: a UdpClient in FixedUpdate; Unreal: an FSocket; Godot:
PacketPeerUDP): one JSON object per physics step, keys = VehicleState field names, SI units,
world x east / y north / z up, body x forward / y left / z up. Here a car drives a steady left
turn, then brakes, so you can watch the seat react:

    drivesim up --profile telemetry          # [services.telemetry] format = "json", port = 4444
    python docs/udp_json_sender.py --port 4444
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import time

G = 9.81


def state(t: float) -> dict[str, object]:
    """A 100 m radius left turn at 20 m/s for 10 s, then braking at 6 m/s² to a stop."""
    radius, v0, decel, turn_s = 100.0, 20.0, 6.0, 10.0
    if t < turn_s:
        v, ax, yaw_rate = v0, 0.0, v0 / radius
        heading = yaw_rate * t
    else:
        v = max(0.0, v0 - decel * (t - turn_s))
        ax, yaw_rate = (-decel if v > 0 else 0.0), 0.0
        heading = v0 / radius * turn_s
    ay = v * yaw_rate  # centripetal, to the left in a left turn
    return {
        "sim_time": t,
        "heading": math.remainder(heading, 2 * math.pi),
        "vx": v, "vy": 0.0, "speed": v,
        "ax": ax, "ay": ay, "az": 0.0,
        "fx": ax, "fy": ay, "fz": G,  # specific force = acceleration − gravity, on the flat
        "yaw_rate": yaw_rate,
        "gear": 3 if v > 0 else 0, "gear_selector": "D",
        "throttle": 0.3 if t < turn_s else 0.0, "brake": 0.0 if t < turn_s else 0.7,
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=4444)
    ap.add_argument("--rate", type=float, default=90.0, help="packets per second")
    ap.add_argument("--seconds", type=float, default=16.0)
    args = ap.parse_args()
    period = 1.0 / args.rate
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        start = time.monotonic()
        for k in range(int(args.seconds * args.rate)):
            packet = {"packet_seq": k, **state(k * period)}  # packet_seq: late and lost packets are seen
            sock.sendto(json.dumps(packet).encode(), (args.host, args.port))
            time.sleep(max(0.0, start + (k + 1) * period - time.monotonic()))


if __name__ == "__main__":
    main()

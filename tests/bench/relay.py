"""The floor for the frame chain: a raw two-hop Zenoh relay with the chain's payload sizes.

    python -m tests.bench.relay ROUTER RIG IN_KEY OUT_KEY OUT_BYTES OUT_TOPIC [codec]

Receives on IN_KEY and, for each sample, puts OUT_BYTES bytes on OUT_KEY whose first 16 bytes
are copied from the input (the sender's sequence number and wall stamp), with the QoS of the
registry's OUT_TOPIC. Same session mode (peer) and QoS as the real chain, no decoding and no
work: what is left is the cost of Zenoh, the processes and the machine.

``codec``: instead, decode each sample as a vehicle state (every check the services make) and
put an encoded platform command carrying its frame, seq and stamp: the least Python work any
cueing process with validated messages does per frame, and no algorithm.
"""

from __future__ import annotations

import signal
import sys
import threading

import zenoh

from drivesim.common.bus import publisher_qos, zenoh_config
from drivesim.common.config import RigConfig
from drivesim.common.messages import PlatformCommand, Pose, VehicleState, decode, encode
from drivesim.common.topics import topic


def main(argv: list[str]) -> int:
    router, rig, in_key, out_key, out_bytes, out_topic = argv[0], argv[1], argv[2], argv[3], int(argv[4]), argv[5]
    codec = argv[6:] == ["codec"]
    cfg = RigConfig().with_overrides(rig=rig, router=router)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    pad = bytes(max(0, out_bytes - 16))
    with zenoh.open(zenoh_config(cfg.zenoh, "peer")) as session:
        pub = session.declare_publisher(out_key, **publisher_qos(topic(out_topic)))

        def on_sample(sample: zenoh.Sample) -> None:
            pub.put(sample.payload.to_bytes()[:16] + pad)

        def on_state(sample: zenoh.Sample) -> None:
            s = decode(VehicleState, sample.payload.to_bytes(), in_key)
            pose = Pose(pitch=0.01 * s.fx, roll=0.01 * s.fy, yaw=0.0)
            cmd = PlatformCommand(frame=s.frame, seq=s.seq, stamp_ns=s.stamp_ns, pose=pose, instance="study",
                                  algorithm="study")  # fmt: skip
            pub.put(encode(cmd))

        session.declare_subscriber(in_key, on_state if codec else on_sample)
        print("ready", flush=True)
        while not stop.wait(0.2):
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""The whole stack at 1000 Hz, recorded: does the recorder lose anything?

    python -m tests.bench.bench_record [--seconds 60] [--rate 1000]

Runs the embedded default's services (emulator, platform armed and following the study cueing
instance, physics at RATE, the scripted driver, cueing, recorder) as separate processes for
SECONDS, then reads the file back with the official mcap reader and checks, key by key, that the
recorded sequence numbers have no gap between the first and the last message (each publisher
numbers its messages), and prints what each publisher says it sent.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from drivesim.common.bus import Bus
from drivesim.common.messages import ControlRequest
from drivesim.services.recorder.summary import summarize
from tests.bench.common import machine, print_table, private_rig, spawn, stop, wait_for
from tests.support.arming import arm_until_active


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--rate", type=float, default=1000.0, help="physics frame rate, Hz")
    opts = parser.parse_args()
    print(f"# recording benchmark on {machine()}")
    work = Path(tempfile.mkdtemp(prefix="drivesim-record-"))
    link = os.path.join(work, "smc3")
    with private_rig() as (cfg, args):
        procs = [
            spawn(args, "run", "recorder", "--set", f'output_dir="{work / "rec"}"'),
            spawn(args, "run", "emulator", "--set", f'link="{link}"'),
            spawn(args, "run", "platform", "--set", f'serial_port="{link}"', "--set", f"frame_rate_hz={opts.rate:g}",
                  "--set", "failover_missed_frames=50"),
            spawn(args, "run", "cueing", "--instance", "study"),
            spawn(args, "run", "input"),
            spawn(args, "run", "physics", "--set", f"rate_hz={opts.rate:g}"),
        ]  # fmt: skip
        try:
            with Bus.open(cfg, "client") as bus:
                names = {"recorder", "emulator", "platform", "cueing", "input", "physics"}
                if not wait_for(lambda: names <= {s for s, _ in bus.alive(0.5)}, 60):
                    raise RuntimeError("the stack did not come up")
                arm_until_active(bus, 40.0)
                t0 = time.monotonic()
                while time.monotonic() - t0 < opts.seconds:
                    time.sleep(1.0)
                sent = {}
                for svc in ("physics", "input", "cueing", "platform"):
                    for _, st in bus.query("status", service=svc).replies:
                        sent.update({f"{svc}:{k}": v for k, v in st.counters.items() if k.endswith(":sent")})
                physics = bus.query("status", service="physics").replies
                missed = physics[0][1].detail.get("missed_frames", -1) if physics else -1
                bus.query("control", ControlRequest(op="stop"), service="recorder")
        finally:
            for p in reversed(procs):
                stop(p)
    files = sorted((work / "rec").glob("*.mcap"))
    rows = []
    total_lost = 0
    for path in files:
        summary = summarize(path)
        for ch in sorted(summary.channels.values(), key=lambda c: c.key):
            if ch.seq.first_seq is None:
                continue
            total_lost += ch.seq.lost
            key = ch.key.split("/", 2)[2]
            rows.append([key, ch.messages, f"{ch.rate_hz:.0f}", ch.seq.first_seq, ch.seq.last_seq, ch.seq.lost])
    print_table(
        f"{opts.seconds:g} s of the stack at {opts.rate:g} Hz, read back with the official mcap reader",
        ["key", "messages", "Hz", "first seq", "last seq", "lost"],
        rows,
    )
    print(f"\nphysics missed frames (deadline overruns, not losses): {missed}; messages lost in the recording: "
          f"{total_lost}; files: {', '.join(f.name for f in files)}")  # fmt: skip
    print("publishers' own counts at the end:", ", ".join(f"{k}={v}" for k, v in sorted(sent.items())))


if __name__ == "__main__":
    main()

"""The viewer: visual–vestibular skew and the viewer's CPU cost.

    python -m tests.bench.bench_viewer [--seconds 30]

Starts physics, the scripted driver, cueing, the SMC3 emulator, the platform and the viewer on a
private rig, arms the seat, opens the driver view (and then the operator view as well) in
headless Chromium, and prints the skew between the frame the driver view drew and the frame the
platform wrote to the serial line at that moment (p50 / p99, frames and ms), and the viewer
process's CPU share with no page, the driver view, and both views open.

Headless Chromium renders WebGL in software on the CPU: its picture rate, and so the skew, is
far worse than a GPU's; the figures bound the pipeline (bus → viewer → page → report), not a
monitor's refresh.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

from drivesim.common.bus import Bus
from drivesim.common.messages import ControlRequest
from drivesim.common.runtime import wait_until
from tests.bench.common import machine, print_table, private_rig, spawn, stop
from tests.support.arming import arm_until_active
from tests.viewer.browser import available, chromium


def _status(bus: Bus, service: str) -> Any:
    res = bus.query("status", timeout_s=2.0, service=service, instance="main")
    return res.replies[0][1] if res.replies else None


def _control(bus: Bus, service: str, op: str, **args: Any) -> Any:
    res = bus.query("control", ControlRequest(op=op, args=dict(args), origin="bench"), service=service, instance="main")
    return res.replies[0][1] if res.replies else None


def _cpu(bus: Bus, seconds: float) -> float:
    """The viewer's CPU share over ``seconds`` (its own 2 s windows, averaged)."""
    samples: list[float] = []

    def enough() -> bool:
        st = _status(bus, "viewer")
        if st is not None:
            samples.append(float(st.detail["cpu_percent"]))
        return len(samples) * 1.0 >= seconds

    wait_until(enough, seconds + 30, interval_s=1.0)
    return sum(samples[2:]) / max(1, len(samples[2:]))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=30.0, help="measuring time per phase (default 30)")
    args = parser.parse_args()
    if why := available():
        print(f"cannot run: {why}")
        return 1
    print(f"viewer benchmark on {machine()}")
    with private_rig() as (cfg, rig_args), tempfile.TemporaryDirectory() as tmp:
        link = Path(tmp) / "smc3"
        procs = [
            spawn(rig_args, "run", "emulator", "--set", f'link="{link}"'),
            spawn(rig_args, "run", "platform", "--set", f'serial_port="{link}"'),
            spawn(rig_args, "run", "physics"),
            spawn(rig_args, "run", "input"),
            spawn(rig_args, "run", "cueing", "--instance", "study"),
            spawn(rig_args, "run", "viewer", "--set", "port=0", "--set", "driver_port=0"),
        ]
        try:
            with Bus.open(cfg, "client") as bus:
                if not wait_until(lambda: _status(bus, "viewer") is not None, 60.0):
                    raise RuntimeError("the viewer did not start")
                from tests.viewer.browser import viewer_urls

                urls = viewer_urls(bus)  # with the operator token
                arm_until_active(bus, 90.0, reset_latched=True)
                idle_cpu = _cpu(bus, args.seconds / 2)
                with chromium(1280, 720) as browser:
                    browser.get(urls["driver_url"])  # type: ignore[attr-defined]
                    wait_until(lambda: browser.execute_script("return window.drivesim.lastDrawn") >= 0, 60.0)  # type: ignore[attr-defined]
                    arm_until_active(bus, 90.0, reset_latched=True)
                    _control(bus, "viewer", "skew", reset=True)
                    driver_cpu = _cpu(bus, args.seconds)
                    reply = _control(bus, "viewer", "skew", samples=True)
                    fps = browser.execute_script("return window.drivesim.drawn")  # type: ignore[attr-defined]
                    browser.execute_script(f"window.open('{urls['operator_url']}')")  # type: ignore[attr-defined]
                    both_cpu = _cpu(bus, args.seconds)
            summary = reply.result["summary"]
            samples = reply.result["samples"]
            frames = sorted(s[1] for s in samples)
            ms = sorted(s[2] for s in samples if s[2] is not None)
            print_table(
                "Driver view: frame drawn vs frame written to the serial line (positive: the picture trails the seat)",
                ["samples", "frames p50", "frames p99", "ms p50", "ms p99", "pictures drawn", "unmatched draws"],
                [[len(frames), summary.get("frames_p50"), summary.get("frames_p99"), summary.get("ms_p50"),
                  summary.get("ms_p99"), fps, summary.get("unmatched")]],
            )  # fmt: skip
            print_table(
                "Viewer process CPU (one core = 100 %)",
                ["no page", "driver view", "driver + operator view"],
                [[round(idle_cpu, 1), round(driver_cpu, 1), round(both_cpu, 1)]],
            )
            if ms:
                print(f"\nskew ms min {ms[0]:.1f}, max {ms[-1]:.1f}; frames min {frames[0]}, max {frames[-1]}")
        finally:
            for p in procs:
                stop(p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

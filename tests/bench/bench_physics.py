"""Physics benchmark: step cost per frame, and frame lateness with the service as its own process.

    python -m tests.bench.bench_physics [--seconds 60] [--rates 90,1000]

Floors, measured in the same run: the step cost of the shell's bookkeeping alone (a core that
only takes ticks), and the lateness of the metronome — the same shell, schedule and message
without vehicle dynamics — so the table shows what physics adds over the machine's own jitter.
"""

from __future__ import annotations

import argparse
import time

from drivesim.common.bus import Bus, Received
from drivesim.common.clock import ManualClock
from drivesim.common.config import RigConfig
from drivesim.common.messages import Controls, GearSelector
from drivesim.common.runtime import Inbox
from drivesim.services.physics.service import PhysicsParams, PhysicsService
from tests.bench.common import machine, print_table, private_rig, spawn, stop, summary, wait_for
from tests.bench.metronome import Metronome, MetronomeParams

# Straight ahead at part throttle: the step-cost runs stay on the start straight (a car that
# crashed would be cheap to step and flatter the figures; step_cost checks it did not).
CONTROLS = Controls(
    steering_wheel_angle=0.0, throttle=0.6, brake=0.0, throttle_raw=0.6, brake_raw=0.0,
    gear_selector=GearSelector.DRIVE,
)  # fmt: skip


def step_cost(core_cls: type, params: object, frames: int) -> list[float]:
    """Microseconds per step() call, driven as the shell drives it (ManualClock, live controls)."""
    clock = ManualClock()
    core = core_cls(params, "main")
    core.start(clock.now_ns())
    inbox = Inbox()
    costs = []
    out: list = []
    for _ in range(frames):
        clock.sleep_until(core.next_wakeup_ns(clock.now_ns()))
        now = clock.now_ns()
        inbox.put_latest("controls", Received(CONTROLS, "k", now, 0))
        t0 = time.perf_counter_ns()
        out = core.step(now, inbox)
        costs.append((time.perf_counter_ns() - t0) / 1e3)
        inbox.clear_step()
    last = next((m for name, m in out if name == "state"), None)
    if core_cls is PhysicsService and last is not None and (last.crashed or last.held or last.speed < 5.0):
        raise RuntimeError(f"the car was not driving at the end of the step-cost run: {last}")
    return costs


def lateness(args: list[str], cfg: RigConfig, target: str, rate: float, seconds: float) -> tuple[list[float], int, int]:
    """Run TARGET as its own process; collect frame lateness (µs) and count missing frame ids."""
    proc = spawn(args, "run", target, "--set", f"rate_hz={rate:g}")
    late: list[float] = []
    frames: list[int] = []
    try:
        with Bus.open(cfg, "peer") as bus:
            sub = bus.subscriber("vehicle_state", "queue", maxlen=2_000_000)
            ctl = bus.publisher("controls")
            if not wait_for(lambda: sub.received > 0, 20):
                raise RuntimeError(f"{target} published nothing")
            sub.drain()  # drop start-up frames
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                ctl.put(CONTROLS)  # keep the car driving (real input at 100 Hz)
                time.sleep(0.01)
                for item in sub.drain():
                    late.append(item.msg.frame_late_ns / 1e3)
                    frames.append(item.msg.frame)
            for item in sub.drain():
                late.append(item.msg.frame_late_ns / 1e3)
                frames.append(item.msg.frame)
    finally:
        stop(proc)
    expected = frames[-1] - frames[0] + 1 if frames else 0
    return late, expected - len(frames), len(frames)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="seconds per lateness run (default 60)")
    parser.add_argument("--rates", default="90,1000", help="frame rates to measure, Hz (default 90,1000)")
    parser.add_argument(
        "--frames", type=int, default=2_000, help="frames for the step-cost runs (on the start straight)"
    )
    parser.add_argument("--step-cost-only", action="store_true", help="skip the 60 s lateness runs")
    opts = parser.parse_args()
    rates = [float(r) for r in opts.rates.split(",")]
    print(f"# physics benchmark on {machine()}")

    rows = []
    floor = summary(step_cost(Metronome, MetronomeParams(rate_hz=90.0), opts.frames))
    rows.append(["floor: tick bookkeeping only", *floor])
    for rate in rates:
        costs = step_cost(PhysicsService, PhysicsParams(rate_hz=rate), opts.frames)
        rows.append([f"physics step at {rate:g} Hz", *summary(costs)])
    print_table("Step cost per frame (µs, in-process)", ["what", "p50", "p99", "max"], rows)

    if opts.step_cost_only:
        return
    rows = []
    with private_rig() as (cfg, args):
        for rate in rates:
            for label, target in (("floor: metronome", "tests.bench.metronome:Metronome"), ("physics", "physics")):
                late, missing, got = lateness(args, cfg, target, rate, opts.seconds)
                p50, p99, mx = summary(late)
                rows.append([f"{label} at {rate:g} Hz", f"{opts.seconds:g}", got, p50, p99, mx, missing])
    print_table(
        "Frame lateness, service in its own process (µs after the deadline)",
        ["what", "s", "frames", "p50", "p99", "max", "missed frames"],
        rows,
    )


if __name__ == "__main__":
    main()

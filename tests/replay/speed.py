"""How fast the lockstep paths run: simulated seconds per wall second (and per CPU second).

    python -m tests.replay.speed [--minutes 3] [--skip-replay]

Records the reference scenario (scripted input → physics → cueing → platform on the ideal
plant, tests/replay/stack.py) closed-loop for ``--minutes`` of simulated time (any length: the
scripted driver laps the track; 27 minutes is the study session), then replays each service
alone against that recording, and prints each run's speed-up over real time with the machine's
load average at its start and end. Run it niced on a shared machine; the per-CPU-second figure is
the steadier of the two, and both are worth comparing only within one run of this tool.
"""

from __future__ import annotations

import argparse
import functools
import logging
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

from tests.replay import stack
from tests.replay.process_replay import SERVICES
from tests.replay.reference import Recording


def timed(what: Callable[[], Any]) -> tuple[Any, float, float]:
    wall, cpu = time.perf_counter(), time.process_time()
    result = what()
    return result, time.perf_counter() - wall, time.process_time() - cpu


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    ap = argparse.ArgumentParser(prog="python -m tests.replay.speed", description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=3.0, help="simulated minutes of the session (default 3)")
    ap.add_argument("--skip-replay", action="store_true", help="only the closed-loop recording, no replays")
    args = ap.parse_args(argv)
    logging.getLogger("drivesim").setLevel(logging.ERROR)  # the plant's port warning, once per build
    sim_s = 60.0 * args.minutes
    load_before = os.getloadavg()[0]
    rows: list[dict[str, Any]] = []
    records, wall, cpu = timed(lambda: stack.record_session(duration_s=sim_s))
    rows.append({"run": "closed loop (input, physics, cueing, platform)", "wall_s": wall, "cpu_s": cpu})
    if not args.skip_replay:
        params = stack.full_params(stack.SESSION_PARAMS)
        recording = Recording(records, params, round(stack.ARM_S * stack.NS_PER_S), {})
        for service in SERVICES:
            _, wall, cpu = timed(functools.partial(service.run, recording, None))
            rows.append({"run": f"replay of {service.name}", "wall_s": wall, "cpu_s": cpu})
    print(
        f"\n{sim_s / 60:g} simulated minutes, {len(records)} messages; "
        f"load average {load_before:.1f} at the start, {os.getloadavg()[0]:.1f} at the end"
    )
    print("| run | wall s | CPU s | × real time | × real time per CPU second |")
    print("|---|---|---|---|---|")
    for r in rows:
        r["simulated_s"] = sim_s
        r["speed_up"] = sim_s / r["wall_s"]
        r["speed_up_per_cpu"] = sim_s / r["cpu_s"]
        print(
            f"| {r['run']} | {r['wall_s']:.1f} | {r['cpu_s']:.1f} | {r['speed_up']:.0f}× "
            f"| {r['speed_up_per_cpu']:.0f}× |"
        )
    return rows


if __name__ == "__main__":
    main()

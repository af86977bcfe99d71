"""The CPU benchmark runs and its figures hang together (a few seconds of each run; never speed)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from tests.bench import bench_cpu


@pytest.mark.slow
def test_a_short_run_measures_the_rig_and_the_floor_consistently(tmp_path: Path) -> None:
    out = tmp_path / "cpu.json"
    bench_cpu.main(["--seconds", "3", "--json", str(out)])
    result = json.loads(out.read_text())
    cores = os.cpu_count() or 1
    rig, floor = result["rig"], result["floor"]
    names = {p["name"] for p in rig["processes"]}
    assert {"router", "physics/main", "input/main", "cueing/study", "platform/main", "recorder/main"} <= names
    tick = 1 / os.sysconf("SC_CLK_TCK")
    for run in (rig, floor):
        assert 2.5 <= run["window_s"] <= 30
        for p in run["processes"]:
            cpu = p["cpu_end_s"] - p["cpu_start_s"]
            assert 0 <= p["percent_of_one_core"] <= 100 * cores, p
            assert p["percent_of_one_core"] == pytest.approx(100 * cpu / run["window_s"])
            # Its threads' CPU is part of it (read inside the process's window; a thread that ended
            # in it, such as a Zenoh blocking-pool thread, is in the process's figure only). Each
            # figure is whole clock ticks, truncated: a thread's difference of two may be one tick
            # over its CPU, the process's one under (CI saw 0.43 s against 0.40 s).
            assert p["threads_s"] and p["thread_count"] > 0
            assert sum(p["threads_s"].values()) <= cpu + (p["thread_count"] + 1) * tick + 1e-9, p
        # ... and, summed over the run, nearly all of it.
        threads = sum(sum(p["threads_s"].values()) for p in run["processes"])
        assert threads >= 0.85 * sum(p["cpu_end_s"] - p["cpu_start_s"] for p in run["processes"])
        counted = [p["percent_of_one_core"] for p in run["processes"] if p["counted_in_total"]]
        assert run["total_percent_of_one_core"] == pytest.approx(sum(counted))
    # The seat was active while measured: the platform wrote frames and took commands.
    assert result["end"]["platform_mode_at_start"] == "active"
    platform = next(p for p in rig["processes"] if p["name"] == "platform/main")
    assert platform["events"] > 0 and platform["detail"]["received"] > 0
    assert platform["us_per_event"] == pytest.approx(
        1e6 * (platform["cpu_end_s"] - platform["cpu_start_s"]) / platform["events"]
    )
    # The floor: one Python process per rig service (the emulator aside), and its messages flowed.
    services = [n for n in names if n not in ("router", "launcher") and not n.startswith("emulator/")]
    assert len(floor["processes"]) == len(services) + 1  # and its router
    assert floor["sink_received"] >= (len(services) - 1) * 90 * floor["window_s"] * 0.5
    assert floor["total_percent_of_one_core"] > 0
    assert result["ratio"] == pytest.approx(rig["total_percent_of_one_core"] / floor["total_percent_of_one_core"])

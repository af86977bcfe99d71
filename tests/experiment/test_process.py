"""Physics and the experiment console as real processes on a real router, answers from a file."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from drivesim.common.messages import Controls, ExperimentPhaseKind, GearSelector
from drivesim.services.experiment import results
from drivesim.services.experiment.report import FIGURE

from ..conftest import Rig, child_env

pytestmark = pytest.mark.slow

PROTOCOL = """name = "proc"
[end]
max_lap_s = 2.0  # the lap ends by time: the test does not drive a whole lap
[[phase]]
name = "familiarise"
kind = "familiarise"
duration_s = 3.0
[[phase]]
name = "laps"
kind = "drive"
laps = 1
[[phase]]
name = "post"
kind = "post_exposure"
"""

# One bad token first: it is reported and the item asked again (the next token answers it).
ANSWERS = "x\n" + "0 1 0 0 2 0 0 1 0 0 0 0 0 0 0 0\n" + "# post\n" + "1 " * 16 + "\n"


def stream_controls(bus, stop: threading.Event) -> None:
    """A driver's input stream at 30 Hz, so physics's own input guard does not hold the car."""
    pub = bus.publisher("controls")
    msg = Controls(
        steering_wheel_angle=0.0,
        throttle=0.2,
        brake=0.0,
        throttle_raw=0.2,
        brake_raw=0.0,
        gear_selector=GearSelector.DRIVE,
    )
    while not stop.wait(1 / 30):
        pub.put(msg)


def test_the_experiment_holds_releases_and_writes_results(rig: Rig, tmp_path: Path) -> None:
    protocol = tmp_path / "proc.toml"
    protocol.write_text(PROTOCOL)
    answers = tmp_path / "answers.txt"
    answers.write_text(ANSWERS)
    out_dir = tmp_path / "results"
    rig.drivesim("run", "physics")
    with rig.client() as bus:
        vehicle = bus.subscriber("vehicle_state", "latest")
        states = bus.subscriber("experiment_state", "queue")
        ssq = bus.subscriber("experiment_ssq", "queue")
        stop = threading.Event()
        feeder = threading.Thread(target=stream_controls, args=(bus, stop), daemon=True)
        feeder.start()
        try:
            # Controls flow: physics lets the car go by itself before the experiment starts.
            assert vehicle.wait_for(lambda s: not s.held, 20.0) is not None, "physics never released the car"
            console_out = (tmp_path / "console.txt").open("w")
            console = rig.drivesim(
                "experiment", "run", "--participant", "T01", "--protocol", str(protocol),
                "--answers", str(answers), "--results", str(out_dir),
                stdout=console_out, stderr=subprocess.STDOUT,
            )  # fmt: skip
            assert states.wait_for(lambda m: m.kind is ExperimentPhaseKind.FAMILIARISE, 20.0) is not None
            # Held by the experiment during familiarisation (controls are still flowing)...
            assert vehicle.wait_for(lambda s: s.held, 5.0) is not None, "the experiment did not hold the car"
            # ...and released for the lap.
            drive = states.wait_for(lambda m: m.kind is ExperimentPhaseKind.DRIVE, 10.0)
            assert drive is not None and drive.phase == "lap 1" and drive.car == "drive"
            assert vehicle.wait_for(lambda s: not s.held and s.speed > 0.1, 5.0) is not None
            assert console.wait(timeout=30) == 0, (tmp_path / "console.txt").read_text()
            published = ssq.wait_for(lambda m: m.label == "post", 5.0)
            assert published is not None and published.total == 3.74 * 21  # all 1: raw 7 + 7 + 7
        finally:
            stop.set()
            feeder.join(2.0)

    text = (tmp_path / "console.txt").read_text()
    assert "'x' is not a rating" in text and "asked again" in text
    folder = out_dir / "T01" / "s1"
    summary = json.loads((folder / results.SUMMARY).read_text())
    assert summary["status"] == "finished" and summary["trials"][0]["ended_by"] == "time"
    rows = list(csv.DictReader((folder / results.TABLE).open()))
    assert [(r["label"], r["total"]) for r in rows] == [("lap 1", "26.18"), ("post", "78.54")]  # raw 1 + 3 + 3
    assert rows[0]["item_01"] == "0" and rows[0]["item_02"] == "1"  # the bad token was never stored

    report = subprocess.run(
        [sys.executable, "-m", "drivesim.services.cli", "experiment", "report", str(out_dir)],
        env=child_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert report.returncode == 0, report.stderr
    assert (out_dir / FIGURE).stat().st_size > 10_000
    assert "| T01 |" in (out_dir / "report.md").read_text()

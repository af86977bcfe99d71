"""The report: totals per lap, the mean, the least-squares trend, the figure and the summary,
from sessions run through the real engine and written by the real results store."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from drivesim.common.messages import PhysicsEvent, PhysicsEventKind
from drivesim.services.experiment.engine import Engine
from drivesim.services.experiment.protocol import load_protocol
from drivesim.services.experiment.report import FIGURE, SUMMARY, least_squares_slope, report_data
from drivesim.services.experiment.results import SessionStore

from ..conftest import child_env

S = 1_000_000_000

# Per participant, how many items are rated "slight" after each lap (0..6): some rise, some stay flat,
# one rises and falls back, as in the paper's Figure 6.
PROFILES = {
    "P01": [0, 1, 1, 2, 3, 4],
    "P02": [0, 0, 0, 0, 0, 0],
    "P03": [1, 2, 2, 3, 4, 6],
    "P04": [0, 1, 2, 1, 0, 0],
    "P05": [0, 0, 1, 1, 1, 2],
    "P06": [0, 0, 0, 0, 0, 0],
}
SLIGHT_ORDER = [1, 2, 4, 3, 10, 15]  # items rated slight, in this order


def answers(n_slight: int) -> list[int]:
    a = [0] * 16
    for item in SLIGHT_ORDER[:n_slight]:
        a[item - 1] = 1
    return a


def run_session(root: Path, participant: str, per_lap: list[int], crash_lap: int | None = None) -> None:
    store, log = SessionStore.open(root, participant)
    engine = Engine(load_protocol("study"), store.session, participant)
    now = 0
    engine.begin(now, log)
    now += 120 * S
    engine.step(now, [])
    for lap, n_slight in enumerate(per_lap, start=1):
        now += 200 * S
        kind = PhysicsEventKind.CRASH if lap == crash_lap else PhysicsEventKind.LAP
        engine.step(now, [PhysicsEvent(kind=kind, sim_time=0.0, lap=lap, lap_time=200.0)])
        for item, value in enumerate(answers(n_slight), start=1):
            engine.answer(now, engine.administration, item, value)
        store.append(engine.take_records())
    for item in range(1, 17):
        engine.answer(now, engine.administration, item, 0)
    store.append(engine.take_records())
    store.write_derived()
    store.close()


def test_least_squares_slope() -> None:
    assert least_squares_slope([(1, 1.0), (2, 3.0), (3, 5.0)]) == pytest.approx(2.0)
    assert least_squares_slope([(1, 2.0), (2, 1.0), (3, 3.0)]) == pytest.approx(0.5)
    assert least_squares_slope([(1, 2.0)]) is None


def test_report_of_six_participants(tmp_path: Path) -> None:
    for participant, per_lap in PROFILES.items():
        run_session(tmp_path, participant, per_lap, crash_lap=3 if participant == "P05" else None)
    data = report_data(tmp_path)
    assert set(data["series"]) == set(PROFILES)
    # Totals: 3.74 × the raw sums; the first items double-load (1: N+O, 2: O, 4: O, 3: O, 10: D, 15: N).
    assert data["series"]["P03"]["totals"][1] == 7.48  # item 1 slight: N and O
    assert data["series"]["P02"]["slope"] == 0.0
    p01 = data["series"]["P01"]["totals"]
    assert data["series"]["P01"]["slope"] == pytest.approx(least_squares_slope(sorted(p01.items())))
    mean = data["mean"]
    assert mean[1] == pytest.approx(sum(data["series"][p]["totals"][1] for p in PROFILES) / 6)
    assert data["mean_slope"] == pytest.approx(least_squares_slope(sorted(mean.items())))
    assert data["mean_slope"] > 0

    out = tmp_path / "report"
    done = subprocess.run(
        [sys.executable, "-m", "drivesim.services.cli", "experiment", "report", str(tmp_path), "--out", str(out)],
        env=child_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    png = (out / FIGURE).read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    md = (out / SUMMARY).read_text()
    assert md.count("| P0") == 6 and "**mean**" in md and f"{data['mean_slope']:+.2f}" in md
    assert "+1.44 per trial" in md and f"]({FIGURE})" in md


def test_report_of_an_empty_folder_says_so(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "drivesim.services.cli", "experiment", "report", str(tmp_path)],
        env=child_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2 and "no SSQ results" in done.stderr

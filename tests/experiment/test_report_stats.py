"""The paper's quantities in the report, checked against values worked out by hand from small
fixed sessions (run through the real engine and written by the real results store)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from drivesim.common.messages import PhysicsEvent, PhysicsEventKind
from drivesim.services.experiment.engine import Engine
from drivesim.services.experiment.protocol import load_protocol
from drivesim.services.experiment.report import FIGURE, load_series, markdown, report_data
from drivesim.services.experiment.results import SUMMARY, SessionStore
from drivesim.services.experiment.service import ExperimentParams, ExperimentService
from drivesim.services.experiment.stats import mean_sd, t975, trend_over_participants

S = 1_000_000_000


def test_mean_and_sample_sd() -> None:
    m = mean_sd([3.0, 4.0, 5.0, 8.0])
    assert m.mean == 5.0 and m.n == 4
    assert m.sd == pytest.approx(math.sqrt((4 + 1 + 0 + 9) / 3))
    assert mean_sd([2.0]).sd is None and mean_sd([]).mean is None


@pytest.mark.parametrize(
    ("df", "table"),  # Student's t, 97.5 % (any printed table)
    [(1, 12.7062), (2, 4.3027), (5, 2.5706), (9, 2.2622), (10, 2.2281), (15, 2.1314), (30, 2.0423), (120, 1.9799)],
)
def test_t_quantile_matches_the_printed_table(df: int, table: float) -> None:
    assert t975(df) == pytest.approx(table, abs=6e-5)


def test_trend_interval_over_participants() -> None:
    t = trend_over_participants([1.0, 2.0, 3.0])
    # mean 2, SD 1, n 3: 2 ± 4.3027 / sqrt(3)
    assert t.slope == pytest.approx(2.0)
    assert t.low == pytest.approx(2.0 - 4.302653 / math.sqrt(3), abs=1e-5)
    assert t.high == pytest.approx(2.0 + 4.302653 / math.sqrt(3), abs=1e-5)
    assert trend_over_participants([1.5]).low is None


# ------------------------------------------------------------------ three sessions by hand

# Per participant: each lap's (how it ends, seconds driven, fatigue rating after it). Fatigue (item
# 2) loads on oculomotor only, so the SSQ total is 3.74 × the rating.
SESSIONS = {
    "PA": ([("lap", 200, 0), ("lap", 210, 0), ("lap", 190, 1), ("lap", 220, 1), ("lap", 180, 2), ("lap", 200, 2)],
           {"age": 22, "sex": "female", "driving_experience_years": 4}),
    "PB": ([("lap", 250, 0), ("lap", 240, 0), ("crash", 30, 0), ("lap", 260, 0), ("lap", 250, 0), ("lap", 250, 0)],
           {"age": 26, "sex": "male", "driving_experience_years": 8}),
    "PC": ([("lap", 150, 1), ("lap", 150, 1), ("lap", 150, 1), ("lap", 150, 2), ("operator", 100, 2), ("lap", 150, 3)],
           {}),
}  # fmt: skip


def run(root: Path, participant: str, laps: list[tuple[str, int, int]], info: dict[str, object]) -> None:
    store, _ = SessionStore.open(root, participant)
    engine = Engine(load_protocol("study"), store.session, participant, participant_info=info)
    now = 0
    engine.begin(now)
    now += 120 * S
    engine.step(now, [])  # familiarisation over
    for ends, seconds, fatigue in laps:
        now += seconds * S
        if ends == "lap":
            engine.step(now, [PhysicsEvent(kind=PhysicsEventKind.LAP, sim_time=0, lap=1, lap_time=seconds)])
        elif ends == "crash":
            engine.step(
                now, [PhysicsEvent(kind=PhysicsEventKind.CRASH, sim_time=0, lap=0, detail={"reason": "barrier"})]
            )
        else:
            engine.mark_crash(now)
        for item in range(1, 17):
            engine.answer(now, engine.administration, item, fatigue if item == 2 else 0)
        store.append(engine.take_records())
    for item in range(1, 17):  # standing, after exposure
        engine.answer(now, engine.administration, item, 0)
    store.append(engine.take_records())
    store.write_derived()
    store.close()


def sample_sd(xs: list[float]) -> float:
    m = sum(xs) / len(xs)
    return math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1))


@pytest.fixture
def results(tmp_path: Path) -> Path:
    for participant, (laps, info) in SESSIONS.items():
        run(tmp_path, participant, laps, info)
    return tmp_path


def test_the_papers_quantities_by_hand(results: Path) -> None:
    r = report_data(results)["results"]
    # Lap time: all 18 laps, crashed ones with the time they were driven (PB lap 3: 30 s, PC lap 5: 100 s).
    laps_min = [s / 60 for laps, _ in SESSIONS.values() for _, s, _ in laps]
    assert r.lap_min.n == 18
    assert r.lap_min.mean == pytest.approx(sum(laps_min) / 18)
    assert r.lap_min.sd == pytest.approx(sample_sd(laps_min))
    # Exposure: 120 s of familiarisation plus the laps (the SSQs took no time here).
    exposure_min = [22.0, (120 + 1280) / 60, (120 + 850) / 60]
    assert r.exposure_min.mean == pytest.approx(sum(exposure_min) / 3)
    assert r.exposure_min.sd == pytest.approx(sample_sd(exposure_min))
    # Slopes of the totals over laps 1..6 (x̄ = 3.5, Sxx = 17.5):
    #   PA ratings 0 0 1 1 2 2: Sxy = 2.5 + 1.5 + 1.5 + 2.5 = 8  → 3.74 × 8/17.5
    #   PB all 0                                                   → 0
    #   PC ratings 1 1 1 2 2 3: Sxy = -2.5 - 1.5 - 0.5 + 1 + 3 + 7.5 = 7 → 3.74 × 7/17.5
    slopes = [3.74 * 8 / 17.5, 0.0, 3.74 * 7 / 17.5]
    mean_slope = sum(slopes) / 3
    half = 4.302653 * sample_sd(slopes) / math.sqrt(3)
    assert r.trend.slope == pytest.approx(mean_slope)
    assert r.trend.low == pytest.approx(mean_slope - half, abs=1e-5)
    assert r.trend.high == pytest.approx(mean_slope + half, abs=1e-5)
    assert report_data(results)["mean_slope"] == pytest.approx(mean_slope)  # complete data: the same
    # Crashes per participant 0, 1, 1.
    assert r.crashes.mean == pytest.approx(2 / 3) and r.crashes.sd == pytest.approx(math.sqrt(1 / 3))
    # Who they are: two gave their age, sex and experience.
    assert r.age.mean == 24.0 and r.age.sd == pytest.approx(math.sqrt(8)) and r.age.n == 2
    assert r.sex == {"female": 1, "male": 1}
    assert r.experience_years.mean == 6.0 and r.experience_years.n == 2
    assert r.synthetic == 0


def test_the_report_puts_them_beside_the_paper(results: Path) -> None:
    md = markdown(load_series(results), FIGURE)
    rows = {line.split("|")[1].strip(): line for line in md.splitlines() if line.startswith("| ")}
    laps_min = [s / 60 for laps, _ in SESSIONS.values() for _, s, _ in laps]
    lap_row = rows["lap time, min (mean ± SD)"]
    assert "3.44 ± 0.94" in lap_row and f"{sum(laps_min) / 18:.2f} ± {sample_sd(laps_min):.2f} (n = 18)" in lap_row
    assert "27.04 ± 2.70" in rows["total exposure, min (mean ± SD)"]
    slopes = [3.74 * 8 / 17.5, 0.0, 3.74 * 7 / 17.5]
    m, half = sum(slopes) / 3, 4.302653 * sample_sd(slopes) / math.sqrt(3)
    assert f"+{m:.2f} (95 % CI {m - half:+.2f} to {m + half:+.2f}), n = 3" in rows["SSQ total per trial (trend)"]
    assert "+1.44" in rows["SSQ total per trial (trend)"]
    assert "0.67 ± 0.58 (n = 3)" in rows["crashes per participant (mean ± SD over sessions)"]
    assert "24.50 ± 2.14" in rows["age, years (mean ± SD)"] and "24.00 ± 2.83 (n = 2)" in rows["age, years (mean ± SD)"]
    assert "female = 5, male = 1" in rows["sex"] and "female = 1, male = 1" in rows["sex"]
    assert "simulated" not in md


def test_participant_info_is_in_the_session_file(results: Path) -> None:
    summary = json.loads((results / "PA" / "s1" / SUMMARY).read_text())
    assert summary["participant_info"] == {"age": 22, "sex": "female", "driving_experience_years": 4}
    assert summary["synthetic"] is False


def test_the_service_takes_participant_info_from_its_parameters() -> None:
    p = ExperimentParams.from_mapping({"participant_age": 31.0, "participant_sex": "female"}, where="experiment")
    assert ExperimentService(p).participant_info() == {"age": 31.0, "sex": "female"}
    assert ExperimentService(ExperimentParams()).participant_info() == {}

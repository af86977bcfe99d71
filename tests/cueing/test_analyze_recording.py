"""The fidelity analysis on a real recording: the whole stack as real processes (router, physics,
scripted driver, cueing study and classical, emulator, platform armed and following study,
recorder) for ~15 s of simulated driving through a curve, then `drivesim analyze` on the file."""

from __future__ import annotations

import json
import math
import uuid
from pathlib import Path
from typing import Any

import pytest

from drivesim.common.messages import VehicleState
from drivesim.common.runtime import wait_until
from tests.conftest import Rig
from tests.platform.test_platform_service import arm_and_wait_active
from tests.recorder.conftest import control, run_tool, start_recorder, status_of

pytestmark = [pytest.mark.slow, pytest.mark.timeout(60)]

DRIVE_S = 15.0  # simulated seconds recorded
# Start shortly before the first turn (90° left at ≈ 988 m): speed up from the hold, brake into
# the turn, drive through it — longitudinal and lateral cues both.
START_DISTANCE_M = 860.0
SPEED_PROFILE = ("[0.0, 940.0, 1000.0]", "[20.0, 20.0, 14.0]")


def _alive(bus: Any, service: str, instance: str = "main") -> bool:
    return status_of(bus, service, instance) is not None


def _finite_numbers(value: Any) -> list[float]:
    if isinstance(value, dict):
        return [x for v in value.values() for x in _finite_numbers(v)]
    if isinstance(value, list):
        return [x for v in value for x in _finite_numbers(v)]
    if isinstance(value, float):
        return [value]
    return [math.nan] if value is None else []  # the report writes NaN as null


def test_analyze_a_recorded_session_of_the_whole_stack(rig: Rig, tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    link = str(tmp_path / f"smc3-{uuid.uuid4().hex[:6]}")
    start_recorder(rig, runs, "autostart=false")
    rig.drivesim("run", "emulator", "--set", f'link="{link}"')
    # The widest watchdog the platform allows: 2 shared cores run nine processes here, and a parked
    # seat would leave the delivered pose nothing to show.
    rig.drivesim(
        "run", "platform", "--set", f'serial_port="{link}"', "--set", 'active="study"',
        "--set", "watchdog_ms=200", "--set", "failover_missed_frames=50",
    )  # fmt: skip
    rig.drivesim("run", "physics", "--set", f"start_distance={START_DISTANCE_M}")
    rig.drivesim("run", "cueing", "--instance", "study")
    rig.drivesim("run", "cueing", "--instance", "classical", "--set", 'algorithm="classical"')
    with rig.client() as bus:
        states = bus.subscriber("vehicle_state", "latest")
        ready = ("recorder", "main"), ("physics", "main"), ("cueing", "study"), ("cueing", "classical")
        assert wait_until(lambda: all(_alive(bus, s, i) for s, i in ready), 30.0)
        assert wait_until(lambda: _alive(bus, "platform") and _alive(bus, "emulator"), 10.0)
        arm_and_wait_active(bus)  # the held car still publishes frames, so study commands flow

        started = control(bus, "start", session_id="fidelity", participant_id="P00")
        assert started.ok, started.error
        rig.drivesim(
            "run", "input",
            "--set", f"script_speed_at_distance={SPEED_PROFILE[0]}",
            "--set", f"script_speeds={SPEED_PROFILE[1]}",
        )  # fmt: skip

        def latest() -> VehicleState | None:
            got = states.latest()
            return got.msg if got is not None else None

        assert wait_until(lambda: (s := latest()) is not None and not s.held, 15.0), "the car never left the hold"
        first = latest()
        assert first is not None
        t0 = first.sim_time
        assert wait_until(lambda: (s := latest()) is not None and s.sim_time - t0 >= DRIVE_S, DRIVE_S + 10.0)
        last = latest()
        assert last is not None and last.speed > 8.0 and last.distance > 1000.0, last
        stopped = control(bus, "stop")
        assert stopped.ok, stopped.error
    recording = Path(str(stopped.result["path"]))
    assert recording.is_file()

    out = tmp_path / "analysis"
    done = run_tool("analyze", str(recording), "--out", str(out), timeout=40.0)
    assert done.returncode == 0, done.stderr
    assert "pitch" in done.stdout and "study" in done.stdout and "classical" in done.stdout

    report = (out / "fidelity.md").read_text()
    metrics = json.loads((out / "fidelity.json").read_text())
    for name in ("timeseries_pitch.png", "timeseries_roll.png", "timeseries_yaw.png", "summary.png"):
        png = out / name
        assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name

    sources = metrics["sources"]
    assert {"delivered", "command:study", "command:classical"} <= set(sources)
    for source in ("command:study", "command:classical"):
        numbers = _finite_numbers(sources[source])
        assert len(numbers) > 50 and all(math.isfinite(x) for x in numbers), source
    assert metrics["duration_s"] >= DRIVE_S * 0.8
    for axis in ("pitch", "roll"):
        m = sources["command:study"][axis]
        assert m["correlation"] > 0.5 and m["gain"] > 0.0, (axis, m)
    # The delivered pose: the launch at the start is always inside the platform's ACTIVE time.
    delivered = sources["delivered"]
    assert delivered["pitch"]["correlation"] > 0.5 and delivered["pitch"]["gain"] > 0.0, delivered["pitch"]
    assert delivered["roll"]["correlation"] is None or delivered["roll"]["correlation"] > 0.5, delivered["roll"]
    # study renders a_x unfiltered: its command is in step with the reference; the platform
    # delivers it later (servo and feedback), never earlier.
    assert abs(sources["command:study"]["pitch"]["delay_ms"]) <= 30.0
    assert sources["delivered"]["pitch"]["delay_ms"] >= sources["command:study"]["pitch"]["delay_ms"] - 10.0

    side = metrics["side_by_side"]
    assert side is not None and side["instances"] == ["classical", "study"]
    assert "## Side by side" in report and "| classical | study |" in report.replace("`", "")

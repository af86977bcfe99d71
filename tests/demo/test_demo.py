"""`drivesim demo` end to end, on a protocol shortened to seconds: every service of the embedded
default starts, the experiment runs from an answers file, and the run ends with a recording,
results, the SSQ report and figure, and the cueing analysis where the summary says."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest

from drivesim.common.recording import open_recording
from tests.conftest import child_env, free_port
from tests.support.protocols import TINY_PROTOCOL

pytestmark = pytest.mark.slow


def test_demo_runs_every_service_and_says_where_everything_is(tmp_path: Path) -> None:
    protocol = tmp_path / "tiny.toml"
    protocol.write_text(TINY_PROTOCOL)
    out = tmp_path / "run"
    router = f"tcp/127.0.0.1:{free_port()}"
    done = subprocess.run(
        [sys.executable, "-m", "drivesim.services.cli", "demo", "--out", str(out), "--protocol", str(protocol),
         "--router", router, "--rig", f"demo{free_port()}"],
        env=child_env(), capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "drivesim demo finished" in done.stdout

    session = json.loads(next((out / "results").glob("*/s*/session.json")).read_text())
    assert session["participant"] == "DEMO"
    csv_rows = next((out / "results").glob("*/s*/ssq.csv")).read_text().strip().splitlines()
    assert len(csv_rows) == 2  # header + the post-exposure SSQ
    assert (out / "report" / "report.md").exists()
    assert list((out / "report").glob("*.png"))

    recordings = sorted((out / "recordings").glob("*.mcap"))
    assert recordings, "no recording was closed"
    topics: set[str] = set()
    for path in recordings:
        with open_recording(path) as rec:
            assert rec.summary is not None
            topics |= set(rec.channels)
    for key in ("physics/state", "input/controls", "cueing/study/command", "platform/state"):
        assert any(t.endswith(key) for t in topics), (key, topics)
    # `drivesim up` starts the recorder first and the others once it has subscribed: the
    # recording holds every service's parameters as it started and physics from its first frame.
    first_seq: dict[str, int] = {}
    with open_recording(recordings[0]) as rec:
        for e in rec.raw():
            key = e.key.split("/", 2)[2]
            first_seq.setdefault(key, msgpack.unpackb(e.data)["seq"])
    assert first_seq.get("physics/state") == 0, first_seq
    # The parameters in any file (`topics`, every file's channels): the experiment's start and
    # splits begin new files, and a service that starts last may publish after the first closed.
    for service in ("platform", "physics", "input", "cueing"):
        assert any(f"/params/{service}/" in t for t in topics), (service, sorted(topics))
    assert (out / "fidelity" / "fidelity.md").exists()
    for where in ("recording", "results", "SSQ report", "cueing analysis"):
        assert where in done.stdout

"""The operator console in a real terminal: tmux runs it, the test types and reads the screen."""

from __future__ import annotations

import csv
import shlex
import shutil
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivesim.common.runtime import wait_until
from drivesim.services.experiment import results

from ..conftest import Rig, child_env

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(shutil.which("tmux") is None, reason="needs tmux (apt-get install -y tmux)"),
]

PROTOCOL = """name = "console"
[[phase]]
name = "familiarise"
kind = "familiarise"
duration_s = 600.0
[[phase]]
name = "post"
kind = "post_exposure"
"""


class Tmux:
    """A private tmux server (its own socket), so nothing else's sessions are touched."""

    def __init__(self) -> None:
        self.socket = f"drivesim-test-{uuid.uuid4().hex[:8]}"

    def __call__(self, *args: str) -> str:
        cmd = ["tmux", "-L", self.socket, "-f", "/dev/null", *args]
        return subprocess.run(cmd, check=True, capture_output=True, text=True, env=child_env()).stdout

    def screen(self) -> str:
        return self("capture-pane", "-p", "-S", "-200", "-t", "console")

    def type(self, text: str) -> None:
        self("send-keys", "-t", "console", "-l", text)
        self("send-keys", "-t", "console", "Enter")

    def wait_for(self, text: str, count: int = 1, timeout_s: float = 20.0) -> None:
        assert wait_until(lambda: self.screen().count(text) >= count, timeout_s), self.screen()


@pytest.fixture
def tmux() -> Iterator[Tmux]:
    t = Tmux()
    try:
        yield t
    finally:
        subprocess.run(["tmux", "-L", t.socket, "kill-server"], capture_output=True)


def test_a_whole_questionnaire_typed_in_a_terminal_with_a_bad_answer(rig: Rig, tmux: Tmux, tmp_path: Path) -> None:
    protocol = tmp_path / "console.toml"
    protocol.write_text(PROTOCOL)
    out = tmp_path / "results"
    console = [
        sys.executable, "-m", "drivesim.services.cli", "experiment", "run", "--participant", "TT",
        "--protocol", str(protocol), "--results", str(out), *rig.args,
    ]  # fmt: skip
    # After the console exits, keep the pane (and its last screen) until the server is killed.
    shell = f"{shlex.join(console)}; echo EXIT=$?; exec cat"
    tmux("new-session", "-d", "-s", "console", "-x", "160", "-y", "60", shell)

    tmux.wait_for("== familiarise")
    tmux.type("?")
    tmux.wait_for("commands: c = mark a crash")
    tmux.type("n")  # the operator ends familiarisation
    tmux.wait_for("== post: SSQ 1")
    tmux.wait_for(" 1/16 General discomfort")
    tmux.type("7")
    tmux.wait_for("asked again")
    assert "not 7" in tmux.screen()
    tmux.wait_for(" 1/16 General discomfort", count=2)  # the same item, asked again
    typed = ["slight", *["0"] * 14, "m"]
    for item, text in enumerate(typed, start=1):
        if item > 1:
            tmux.wait_for(f"{item:2d}/16 ")
        tmux.type(text)
    tmux.wait_for("SSQ 1 (post) complete: total 14.96")
    tmux.wait_for("EXIT=0")
    assert "session TT-s1 finished" in tmux.screen()

    rows = list(csv.DictReader((out / "TT" / "s1" / results.TABLE).open()))
    assert len(rows) == 1
    items = [int(rows[0][f"item_{i:02d}"]) for i in range(1, 17)]
    assert items == [1, *[0] * 14, 2]  # the bad 7 was never stored
    assert (rows[0]["location"], rows[0]["total"]) == ("standing", "14.96")


DRIVE_PROTOCOL = """name = "ack"
[end]
max_lap_s = 600.0
[[phase]]
name = "familiarise"
kind = "familiarise"
duration_s = 600.0
[[phase]]
name = "laps"
kind = "drive"
laps = 1
[[phase]]
name = "post"
kind = "post_exposure"
"""


def test_every_entry_is_acknowledged_and_the_status_line_stays_at_the_bottom(
    rig: Rig, tmux: Tmux, tmp_path: Path
) -> None:
    protocol = tmp_path / "ack.toml"
    protocol.write_text(DRIVE_PROTOCOL)
    console = [
        sys.executable, "-m", "drivesim.services.cli", "experiment", "run", "--participant", "TA",
        "--protocol", str(protocol), "--results", str(tmp_path / "results"), *rig.args,
    ]  # fmt: skip
    shell = f"{shlex.join(console)}; echo EXIT=$?; exec cat"
    height = 24
    tmux("new-session", "-d", "-s", "console", "-x", "150", "-y", str(height), shell)

    def bottom() -> str:
        return tmux("capture-pane", "-p", "-t", "console").splitlines()[-1]

    tmux.wait_for("== familiarise")
    assert wait_until(
        lambda: bottom().startswith(" familiarise | lap 0/1 | time 00:") and "exposure" in bottom(), 20.0
    ), tmux.screen()
    tmux.type("n")
    tmux.wait_for("familiarise ended by the operator at exposure 00:")
    tmux.wait_for("== lap 1 of 1")
    for _ in range(12):  # scroll the log well past one screen: the status line stays put
        tmux.type("?")
    tmux.type("f 3")
    tmux.wait_for("FMS 3 recorded at exposure 00:")
    assert " lap 1 at 00:" in tmux.screen()
    assert wait_until(lambda: "FMS 3" in bottom() and "lap 1/1" in bottom() and "lap time" in bottom(), 20.0), (
        tmux.screen()
    )
    assert "seat ?" in bottom() and "rec -" in bottom()  # no platform, no recorder on this rig
    tmux.type("f 30")
    tmux.wait_for("! ")  # refused, and said so: nothing recorded
    assert "FMS 30 recorded" not in tmux.screen()
    tmux.type("c")
    tmux.wait_for("crash marked at exposure 00:")
    tmux.wait_for(" 1/16 General discomfort")
    tmux.type("abort")
    tmux.wait_for("type yes")
    tmux.type("yes")
    tmux.wait_for("aborted by the operator: recorded at exposure 00:")
    tmux.wait_for("EXIT=1")

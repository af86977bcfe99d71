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

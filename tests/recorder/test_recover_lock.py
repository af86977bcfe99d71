"""``drivesim recover`` and a live recorder's ``.part``: the writer's ``flock`` is respected.

The writer here is a real :class:`RecordingFile` in a second process (it takes the lock the way the
recorder does), so the lock the command meets is a real one held by another process."""

from __future__ import annotations

import fcntl
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import pytest

from drivesim.services.recorder import recover as recover_module
from drivesim.services.recorder.mcapfile import RecordingFile
from drivesim.services.recorder.recover import LiveRecording, lock_holders, recover

from ..conftest import child_env
from .conftest import run_tool

WRITER = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    from drivesim.services.recorder.mcapfile import RecordingFile
    f = RecordingFile(Path(sys.argv[1]), chunk_size=4096)
    f.add_metadata("drivesim.session", {"rig": "lab"})
    ch = f.channel("drivesim/lab/blob", "zenoh/bytes", None, "lab")
    for i in range(500):
        f.add(ch, 1_000_000_000 + i * 1_000_000, 0, bytes([i % 256]) * 20)
    f.flush()
    print("writing", flush=True)
    sys.stdin.read()  # until the test closes our stdin; then die without closing the file
    """
)


def _start_writer(final: Path) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(final)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=child_env(),
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()  # blocks until the writer holds its lock and has flushed
    assert line.strip() == "writing", f"writer did not start (exit {proc.poll()})"
    return proc


def _stop(proc: subprocess.Popen[str]) -> None:
    assert proc.stdin is not None
    proc.stdin.close()
    proc.wait(timeout=30)


def test_recover_refuses_a_part_a_live_recorder_in_another_process_holds(tmp_path: Path) -> None:
    final = tmp_path / "run.mcap"
    part = tmp_path / "run.mcap.part"
    writer = _start_writer(final)
    try:
        before = part.read_bytes()
        assert before  # the writer has written records: this is not the "empty" case
        done = run_tool("recover", str(part))
        assert done.returncode == 1, done.stdout + done.stderr
        assert "live recorder" in done.stderr and "Nothing was touched" in done.stderr
        holders = lock_holders(part)
        assert holders == [writer.pid] or holders == []  # /proc/locks may not map this file system
        if holders:
            assert f"pid {writer.pid}" in done.stderr
        # Untouched: the source as it was, no output and no scratch file next to it.
        assert part.read_bytes() == before
        assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap.part"]
    finally:
        _stop(writer)

    # The writer is gone (the kernel let go of its lock): now the same file is a leftover to recover.
    done = run_tool("recover", str(part))
    assert done.returncode == 0, done.stderr
    assert final.exists() and "500 messages" in done.stdout


def test_recover_refuses_while_another_descriptor_holds_the_lock(tmp_path: Path) -> None:
    live = RecordingFile(tmp_path / "a.mcap", chunk_size=4096)  # holds the flock on its own descriptor
    live.add_metadata("drivesim.session", {"rig": "lab"})
    live.flush()
    with pytest.raises(LiveRecording, match="live recorder"):
        recover(live.part_path)
    assert not (tmp_path / "a.mcap").exists() and not (tmp_path / "a.mcap.recovering").exists()
    live.close()  # renamed to its final name and the lock let go


def test_recover_holds_the_lock_while_it_works(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # A writer that died mid-file: its bytes, and no lock held any more.
    writer = _start_writer(tmp_path / "b.mcap")
    _stop(writer)
    part = tmp_path / "b.mcap.part"
    seen: list[str] = []
    real_rebuild = recover_module._rebuild

    def probing_rebuild(*args: Any, **kwargs: Any) -> None:
        probe = os.open(part, os.O_RDONLY)  # what a recorder starting now would try
        try:
            fcntl.flock(probe, fcntl.LOCK_EX | fcntl.LOCK_NB)
            seen.append("free")
        except BlockingIOError:
            seen.append("held")
        finally:
            os.close(probe)
        real_rebuild(*args, **kwargs)

    monkeypatch.setattr(recover_module, "_rebuild", probing_rebuild)
    report = recover(part)
    assert report.messages == 500
    assert seen == ["held"]  # a starting recorder would find it live and leave it to this recovery

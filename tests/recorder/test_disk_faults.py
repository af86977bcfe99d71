"""Disk full and unwritable, for real: a small tmpfs mounted for the test (root only; skipped with
the reason otherwise). The recorder reports the fault, stops cleanly, keeps running, and what it
wrote stays readable by the official MCAP reader."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivesim.common.runtime import wait_until

from ..conftest import Rig
from .conftest import burst_sent, control, read_recording, recording, start_burst, start_recorder, status_of

pytestmark = pytest.mark.slow


def _mount(target: Path, options: str) -> None:
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(target)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.decode().strip() or 'mount failed'}); needs root")


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 512 KiB tmpfs, unmounted after the test."""
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    target = tmp_path / "disk"
    target.mkdir()
    _mount(target, "size=512k,mode=0755")
    try:
        yield target
    finally:
        subprocess.run(["umount", "-l", str(target)], check=False)


def test_disk_full_reports_a_fault_keeps_running_and_leaves_a_readable_file(rig: Rig, small_disk: Path) -> None:
    out = small_disk / "runs"
    # No free-space margin: the writes themselves must hit ENOSPC.
    start_recorder(rig, out, "min_free_bytes=0", "chunk_size_bytes=16384", "flush_interval_s=0.2")
    with rig.client() as bus:
        events = bus.subscriber("recorder_events", "queue")
        assert wait_until(lambda: recording(bus), 20.0, 0.1)
        start_burst(rig, 1000, 1_000_000)

        def faulted() -> bool:
            st = status_of(bus, "recorder")
            return st is not None and st.counters.get("write_faults", 0) >= 1

        assert wait_until(faulted, 60.0, 0.2), "the disk never filled up, or the fault was not reported"
        st = status_of(bus, "recorder")
        assert st is not None
        assert "No space left on device" in st.last_error and "recording stopped" in st.last_error
        assert st.lifecycle.value == "running" and st.detail["recording"] is False
        fault = events.wait_for(lambda e: e.kind.value == "fault", 5.0)
        assert fault is not None and "No space left" in fault.reason and fault.messages > 0

        # Still serving: a new start is refused with the reason while the disk is full...
        again = control(bus, "start", session_id="retry")
        assert not again.ok and "No space left" in again.error
        sent = burst_sent(bus)
        assert wait_until(lambda: burst_sent(bus) > sent, 5.0)  # the rig itself carries on
        assert status_of(bus, "recorder") is not None

    kept = [p for p in out.iterdir() if p.name.endswith((".mcap", ".mcap.part"))]
    assert len(kept) == 1, list(out.iterdir())
    assert kept[0].name.endswith(".mcap"), "the file was cut at a record boundary and ended"
    assert fault.path == str(kept[0])
    rec = read_recording(kept[0])
    seqs = rec.seqs(f"drivesim/{rig.name}/input/controls")
    assert len(seqs) > 100 and seqs == list(range(len(seqs)))
    assert "drivesim.session" in rec.metadata


def test_unwritable_output_folder_is_a_clear_fault_not_a_crash(rig: Rig, tmp_path: Path) -> None:
    if os.geteuid() != 0:
        pytest.skip("mounting a read-only tmpfs needs root")
    target = tmp_path / "ro"
    target.mkdir()
    _mount(target, "size=64k,ro")
    try:
        start_recorder(rig, target / "runs")
        with rig.client() as bus:

            def faulted() -> bool:
                st = status_of(bus, "recorder")
                return st is not None and st.counters.get("write_faults", 0) >= 1

            assert wait_until(faulted, 20.0, 0.1)
            st = status_of(bus, "recorder")
            assert st is not None and st.lifecycle.value == "running"
            assert "Read-only file system" in st.last_error and str(target / "runs") in st.last_error
            refused = control(bus, "start")
            assert not refused.ok and "Read-only file system" in refused.error
    finally:
        subprocess.run(["umount", "-l", str(target)], check=False)

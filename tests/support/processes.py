"""Ending the processes a test started: SIGTERM to all first (so they stop together and a seat
parks), then each gets its time before SIGKILL."""

from __future__ import annotations

import os
import signal
import subprocess
from collections.abc import Iterable
from typing import Any


def stop_all(procs: Iterable[subprocess.Popen[Any]], timeout_s: float = 5.0, whole_group: bool = False) -> None:
    """``whole_group``: a process started in a session of its own is killed with its children."""
    procs = list(procs)
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    for proc in procs:
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            if whole_group:
                os.killpg(proc.pid, signal.SIGKILL)
            else:
                proc.kill()
            proc.wait()

"""Runs the LSL tests (lsl_private.py) in a network namespace of their own with only loopback up:
nothing LSL multicasts can reach the lab network."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys

import pytest

from ..conftest import REPO, child_env


def _can_unshare() -> bool:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return False
    probe = subprocess.run(["unshare", "-n", "true"], capture_output=True)
    return probe.returncode == 0


@pytest.mark.slow
@pytest.mark.skipif(not _can_unshare(), reason="needs unshare -n (root or user namespaces) and ip (iproute2)")
def test_lsl_in_a_private_network_namespace() -> None:
    inner = f"ip link set lo up && exec {sys.executable} -m pytest -q -p no:cacheprovider tests/lsl/lsl_private.py"
    done = subprocess.run(
        ["unshare", "-n", "sh", "-c", inner], cwd=REPO, env=child_env(), capture_output=True, text=True, timeout=240
    )
    assert done.returncode == 0, done.stdout[-6000:] + done.stderr[-2000:]
    assert re.search(r"^3 passed", done.stdout, re.MULTILINE), done.stdout[-2000:]  # none skipped

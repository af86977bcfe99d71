"""A hostile flood on a running rig: the embedded default driving with the seat active, and one
process putting malformed and extreme messages on every key as fast as it can (tests/load/flood.py).

The seat must stay ACTIVE with no write gap above 2 frames, or — if the host truly cannot keep
up — be parked by the watchdog: never latched in FAULT, never frozen tilted. Every service must
stay alive. The figures are printed (pytest -s)."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

from tests.conftest import Rig, child_env
from tests.load.loaded_rig import (
    FRAME_S,
    LoadedRun,
    check_never_latched_where_it_stands,
    describe,
    run_loaded,
    write_gaps,
)

pytestmark = pytest.mark.slow

FLOOD_S = float(os.environ.get("DRIVESIM_FLOOD_S", "60"))
SECURED_FLOOD = pytest.mark.skipif(
    not os.environ.get("DRIVESIM_TIMING_ACCEPTANCE"),
    reason="a second 60 s flood, on a secured rig: a load measurement run by hand on a quiet machine "
    "(DRIVESIM_TIMING_ACCEPTANCE=1); CI runs the open rig's flood above",
)


@pytest.fixture(scope="module")
def flood_run(tmp_path_factory: pytest.TempPathFactory) -> LoadedRun:
    """One 60 s flood on a running embedded rig, shared by the tests below."""

    def flood(rig: Rig) -> subprocess.Popen:
        # The flood puts on platform/state and platform/events too (anyone may, on an open rig).
        return subprocess.Popen(
            [sys.executable, "-m", "tests.load.flood", "--rig", rig.name, "--router", rig.router,
             "--seconds", str(FLOOD_S)],
            env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip

    return run_loaded(tmp_path_factory, "flood", flood)


def test_a_hostile_flood_kills_no_service(flood_run: LoadedRun) -> None:
    """The flood ran, and every service answered its status query after it."""
    sent = re.search(r"flood: (\d+) messages on (\d+) keys", flood_run.load_output)
    assert sent is not None and int(sent.group(1)) > 0, flood_run.load_output
    assert flood_run.alive and all(flood_run.alive.values()), flood_run.alive


def test_a_hostile_flood_kills_no_service_and_never_leaves_the_seat_latched_where_it_stands(
    flood_run: LoadedRun,
) -> None:
    """ACTIVE throughout, or parked (the host could not keep up): never latched where the seat
    stands. An expected failure until the platform judged lost drive against the target the
    firmware holds and set aside answers bunched after a stall (2026-12-21); since then every run
    seen, quiet or in CI, ended in an allowed outcome (docs/platform.md, 'A hostile flood')."""
    run = flood_run
    sent = re.search(r"flood: (\d+) messages on (\d+) keys in ([\d.]+) s \((\d+)/s\)", run.load_output)
    print(f"\nflood: {sent.group(0) if sent else run.load_output.strip()}\n{describe(run)}")
    assert sent is not None and int(sent.group(1)) > 0
    check_never_latched_where_it_stands(run)


@pytest.mark.xfail(
    strict=False,
    reason="issue #17: under the flood the emulator still sees write gaps of 0.2-0.45 s on this 2-core VM: its "
    "firmware thread waits in poll() for the kernel's tty work, a normal-priority kworker on a saturated host "
    "(0-3 % idle during the flood; docs/platform.md, 'What starves that kworker')",
)
def test_while_active_under_the_flood_no_write_gap_exceeds_two_frames(flood_run: LoadedRun) -> None:
    modes = [m for m, _ in flood_run.seen]
    if not all(m == "active" for m in modes):
        pytest.skip("the seat was parked: the other outcome the issue allows")
    gaps = write_gaps(flood_run)
    assert gaps[-1] <= 2 * FRAME_S + 0.001, f"write gap {gaps[-1] * 1e3:.1f} ms"


@pytest.fixture(scope="module")
def secured_flood_run(tmp_path_factory: pytest.TempPathFactory) -> LoadedRun:
    """The same flood on a secured rig (mutual TLS, the router's access list), sent with the
    viewer's certificate: a rig process gone wrong, or a stranger who took its key. The viewer may
    put only on its own keys; the router refuses the rest before they reach any service."""

    def flood(rig: Rig) -> subprocess.Popen:
        return subprocess.Popen(
            [sys.executable, "-m", "tests.load.flood", "--rig", rig.name, "--router", rig.router,
             "--seconds", str(FLOOD_S), "--certs", rig.certs, "--identity", "viewer"],
            env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip

    return run_loaded(tmp_path_factory, "secured-flood", flood, secured=True)


@SECURED_FLOOD
def test_on_a_secured_rig_the_flood_kills_no_service_and_never_leaves_the_seat_latched_where_it_stands(
    secured_flood_run: LoadedRun,
) -> None:
    """The router refuses every put the viewer may not make, yet on a secured rig every sample
    passes the router, the frames too: the flood still costs the router and the host (2026-12-21
    on 2 cores: the watchdog parked, docs/platform.md, 'A hostile flood'). The verdict is the
    open rig's: ACTIVE throughout or parked, never latched where the seat stands."""
    run = secured_flood_run
    sent = re.search(r"flood: (\d+) messages on (\d+) keys in ([\d.]+) s \((\d+)/s\)", run.load_output)
    print(f"\nsecured flood: {sent.group(0) if sent else run.load_output.strip()}\n{describe(run)}")
    assert sent is not None and int(sent.group(1)) > 0
    assert run.alive and all(run.alive.values()), run.alive
    check_never_latched_where_it_stands(run)

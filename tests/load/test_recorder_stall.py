"""R25, recording never affects control: the embedded default driving with the seat ACTIVE while
the recorder is stopped (SIGSTOP) for 10 s, as a recorder stalled on a slow disk or a frozen
process would be (tests/load/stall.py). Every setpoint and state the seat's chain publishes is
also recorded with congestion BLOCK, so a stalled subscriber must not block the chain.

Asserted: the seat stays ACTIVE throughout (0 failsafe trips), every service is alive at the end
and the recorder's file reads back; the write period's p99 during the stall against the 5 s
before it (R25: < 5 % change) is printed and asserted. ``DRIVESIM_STALL_S`` sets the stall (45 s
were tried too: about 8 MB of the rig's traffic held for the stopped recorder).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

from drivesim.common.percentile import percentile
from tests.conftest import Rig, child_env
from tests.load.loaded_rig import LoadedRun, check_never_latched_where_it_stands, describe, run_loaded

# By hand, like the other timing acceptance runs: on a machine busy with other rigs a trip can
# come from the load alone (tests/load/test_overload.py), and CI's serial lane is full.
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not os.environ.get("DRIVESIM_TIMING_ACCEPTANCE"),
        reason="timing acceptance run: run with DRIVESIM_TIMING_ACCEPTANCE=1 on a quiet machine",
    ),
]
STALL_S = float(os.environ.get("DRIVESIM_STALL_S", "10"))


@pytest.fixture(scope="module")
def stall_run(tmp_path_factory: pytest.TempPathFactory) -> LoadedRun:
    def stall(rig: Rig) -> subprocess.Popen:
        return subprocess.Popen(
            [sys.executable, "-m", "tests.load.stall", "--rig", rig.name, "--router", rig.router,
             "--service", "recorder", "--stall-s", str(STALL_S)],
            env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip

    return run_loaded(tmp_path_factory, "recorder-stall", stall)


def test_a_stalled_recorder_neither_trips_nor_slows_the_seat(stall_run: LoadedRun) -> None:
    run = stall_run
    m = re.search(r"stopped at ([\d.]+) continued at ([\d.]+)", run.load_output)
    assert m is not None, run.load_output
    stop, cont = float(m.group(1)), float(m.group(2))
    before = [b - a for a, b in zip(run.writes, run.writes[1:], strict=False) if stop - 5.0 <= a and b < stop]
    during = [b - a for a, b in zip(run.writes, run.writes[1:], strict=False) if stop <= a and b < cont]
    p99_before, p99_during = percentile(before, 99) * 1e3, percentile(during, 99) * 1e3
    gap, at = max((b - a, a) for a, b in zip(run.writes, run.writes[1:], strict=False))
    print(
        f"\n{run.load_output.strip()}\n{describe(run)}\nrecorder stall: write period p99 {p99_before:.2f} ms in the "
        f"5 s before, {p99_during:.2f} ms during the {STALL_S:.0f} s stall ({len(during)} periods); "
        f"change {100 * (p99_during - p99_before) / p99_before:+.1f} %; largest write gap {gap * 1e3:.1f} ms, "
        f"{at - stop:+.1f} s from the stop ({at - cont:+.1f} s from the continue)"
    )
    check_never_latched_where_it_stands(run)
    assert all(mode == "active" for mode, _ in run.seen), f"a trip while the recorder stalled: {run.seen}"
    assert len(during) > 0.9 * STALL_S * 180, "the seat was hardly written during the stall"
    assert p99_during <= 1.05 * p99_before, (p99_before, p99_during)

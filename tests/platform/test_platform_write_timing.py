"""When the core writes: a fresh command goes to the serial line at once, and writes are never
closer together than the envelope's frame period, whatever the arrival timing."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

from hypothesis import given, settings
from hypothesis import strategies as st
from platform_sim import MS, IdealPlant, check_frames

from drivesim.services.platform import smc3
from drivesim.services.platform.core import CoreConfig, Mode, PlatformCore
from drivesim.services.platform.envelope import PoseCommand

CFG = CoreConfig()
PERIOD_NS = round(CFG.limits.frame_period_s * 1e9)
TICK_NS = 5 * MS


def drive(
    arrivals_ns: list[int], pose_fn: Callable[[int], tuple[float, float, float]], end_ns: int
) -> tuple[list, IdealPlant]:
    """Feed commands at the given times and shell ticks every 5 ms; return per-step records."""
    core = PlatformCore(CFG, now_ns=0)
    plant = IdealPlant(core)
    events = sorted({*arrivals_ns, *range(TICK_NS, end_ns, TICK_NS)})
    arrivals = set(arrivals_ns)
    steps = []
    seq = 0
    armed = False
    for now in events:
        cmd = None
        if now in arrivals:
            seq += 1
            cmd = PoseCommand(seq, now, *pose_fn(now))
        if not armed and now >= 100 * MS:
            assert core.arm(now) is None
            armed = True
        out = core.step(now, cmd)
        plant.apply(now, out)
        wrote = bool(out.serial and smc3.decode_targets(out.serial))
        steps.append((now, cmd is not None, core.mode, wrote))
    return steps, plant


def sway(now_ns: int) -> tuple[float, float, float]:
    t = now_ns / 1e9
    return (math.radians(2.0) * math.sin(1.3 * t), math.radians(3.0) * math.sin(0.7 * t), 0.0)


def test_at_90_hz_every_command_is_written_on_arrival_and_ticks_take_no_slot() -> None:
    arrivals = [round(k * 1e9 / 90) for k in range(1, 90 * 6)]
    steps, _ = drive(arrivals, sway, 6000 * MS)
    active = [s for s in steps if s[2] is Mode.ACTIVE]
    assert len(active) > 200, "the core never became active"
    with_command = [s for s in active if s[1]]
    ticks_only = [s for s in active if not s[1]]
    assert all(wrote for _, _, _, wrote in with_command)
    assert not any(wrote for _, _, _, wrote in ticks_only)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(1, 30), min_size=150, max_size=400), st.floats(0.1, 2.0))
def test_writes_keep_the_frame_period_and_the_limits_for_any_arrival_timing(gaps_ms: list[int], hz: float) -> None:
    arrivals, t = [], 0
    for gap in gaps_ms:
        t += gap * MS
        arrivals.append(t)
    amp = math.radians(6.0)

    def pose(now_ns: int) -> tuple[float, float, float]:
        w = 2 * math.pi * hz * now_ns / 1e9
        return (amp * math.sin(w), amp * math.cos(w), amp * math.sin(0.5 * w))

    # Arm only after a steady second: prefix a 90 Hz stream so arming succeeds.
    prefix = [round(k * 1e9 / 90) for k in range(1, 130)]
    shifted = [prefix[-1] + a for a in arrivals]
    _steps, plant = drive(prefix + shifted, pose, shifted[-1] + 500 * MS)
    times = [t for t, _ in plant.frames]
    assert all(b - a >= PERIOD_NS for a, b in itertools.pairwise(times))
    # One limiter step per write: the per-frame limits hold over the write sequence itself.
    check_frames([(k * PERIOD_NS, c) for k, (_, c) in enumerate(plant.frames)], CFG.limits, CFG.kinematics)

"""The physics service: frame clock, input guard, controls, lockstep — as a core and as a process."""

from __future__ import annotations

import pytest

from drivesim.common.bus import Received
from drivesim.common.messages import (
    ControlRequest,
    Controls,
    GearSelector,
    PhysicsEventKind,
    VehicleState,
    decode,
    encode,
)
from drivesim.common.runtime import ControlError, Inbox, wait_until
from drivesim.services.physics.service import PhysicsParams, PhysicsService

from ..conftest import Rig

PERIOD_NS = round(1e9 / 90)


def controls(throttle: float = 1.0, steer: float = 0.0) -> Controls:
    return Controls(
        steering_wheel_angle=steer,
        throttle=throttle,
        brake=0.0,
        throttle_raw=throttle,
        brake_raw=0.0,
        gear_selector=GearSelector.DRIVE,
    )


def run_frames(svc: PhysicsService, start_ns: int, n: int, feed: Controls | None) -> tuple[list, int]:
    """Step the core as the shell would, n frames, feeding ``feed`` every frame; returns outputs."""
    out = []
    now = start_ns
    inbox = Inbox()
    for _ in range(n):
        now = svc.next_wakeup_ns(now) or now
        if feed is not None:
            inbox.put_latest("controls", Received(feed, "k", now, 0))
        out.extend(svc.step(now, inbox))
        inbox.clear_step()
    return out, now


def states(outputs: list) -> list[VehicleState]:
    return [m for name, m in outputs if name == "state"]


def test_without_input_the_car_is_held_and_input_releases_it() -> None:
    svc = PhysicsService(PhysicsParams(), "main")
    svc.start(0)
    out, now = run_frames(svc, 0, 30, None)
    held = states(out)
    assert all(s.held and s.speed == 0.0 for s in held)
    assert [s.frame for s in held] == list(range(1, 31))
    assert any(m.kind is PhysicsEventKind.HOLD for name, m in out if name == "events")

    out, now = run_frames(svc, now, 180, controls())
    driven = states(out)
    assert not driven[-1].held
    assert driven[-1].speed > 5.0  # two seconds of full throttle
    assert any(m.kind is PhysicsEventKind.RELEASE for name, m in out if name == "events")

    # Input goes silent: held again after the timeout, and stays still.
    out, _ = run_frames(svc, now, 90, None)
    assert states(out)[-1].held and states(out)[-1].speed == 0.0


def test_skipped_frames_are_counted_and_caught_up() -> None:
    svc = PhysicsService(PhysicsParams(), "main")
    svc.start(0)
    run_frames(svc, 0, 10, controls())
    deadline = svc.next_wakeup_ns(0)
    assert deadline is not None
    stalled = deadline + 5 * PERIOD_NS + PERIOD_NS // 2  # five and a half frames late
    inbox = Inbox()
    inbox.put_latest("controls", Received(controls(), "k", stalled, 0))
    out = svc.step(stalled, inbox)
    (state,) = states(out)
    assert svc.counters.get("missed_frames") == 5
    assert state.frame == 16  # frame ids keep pace with the schedule
    assert state.sim_time == pytest.approx(16 / 90)
    assert PERIOD_NS // 2 - 1000 < state.frame_late_ns < PERIOD_NS // 2 + 1000


def test_lockstep_is_bit_identical_and_steps_only_on_demand() -> None:
    runs = []
    for _ in range(2):
        svc = PhysicsService(PhysicsParams(lockstep=True), "main")
        svc.start(0)
        assert svc.next_wakeup_ns(0) is None
        inbox = Inbox()
        inbox.put_latest("controls", Received(controls(0.7, -0.1), "k", 0, 0))  # gently right, off the edge
        assert svc.step(123, inbox) == []  # no frame without a step request
        svc.control("step", {"n": 400}, 0)
        runs.append([encode(m) for name, m in svc.take_outputs() if name == "state"])
    assert len(runs[0]) == 400
    assert runs[0] == runs[1]
    last = decode(VehicleState, runs[0][-1])
    assert last.frame == 400 and last.speed > 1.0 and last.yaw_rate < 0.0 and not last.crashed


def test_controls_are_checked() -> None:
    svc = PhysicsService(PhysicsParams(), "main")
    svc.start(0)
    with pytest.raises(ControlError, match="lane"):
        svc.control("reset", {"lane": 7}, 0)
    with pytest.raises(ControlError, match="distance"):
        svc.control("reset", {"distance": -1.0}, 0)
    with pytest.raises(ControlError, match="lockstep"):
        svc.control("step", {"n": 1}, 0)
    with pytest.raises(ControlError, match="unknown operation"):
        svc.control("fly", {}, 0)


@pytest.mark.slow
def test_physics_process_publishes_every_frame_and_obeys_controls(rig: Rig) -> None:
    rig.drivesim("run", "physics")
    with rig.client() as bus:
        sub = bus.subscriber("vehicle_state", "queue")
        events = bus.subscriber("physics_events", "queue")
        assert sub.wait(20.0), "no vehicle state"
        sub.drain()
        first = sub.wait_for(lambda s: True, 5.0)
        assert first is not None and first.held

        # A second of frames: consecutive ids at the frame rate, no gaps.
        assert wait_until(lambda: len(sub._queue) >= 90, 5.0)
        frames = [r.msg.frame for r in sub.drain()]
        assert frames == list(range(frames[0], frames[0] + len(frames)))

        pub = bus.publisher("controls")

        def moving() -> bool:
            pub.put(controls())
            items = sub.drain()
            return bool(items) and not items[-1].msg.held and items[-1].msg.speed > 2.0

        assert wait_until(moving, 10.0, interval_s=0.01)

        res = bus.query("control", ControlRequest(op="reset", args={"distance": 100.0, "lane": 1}), service="physics")
        assert res.replies[0][1].ok, res.replies[0][1].error
        assert events.wait_for(lambda e: e.kind is PhysicsEventKind.RESET, 5.0) is not None
        after = sub.wait_for(lambda s: s.lane == 1, 5.0)
        assert after is not None and abs(after.distance - 100.0) < 5.0

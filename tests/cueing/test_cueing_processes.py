"""Physics and cueing as real processes on a real router: one command per frame, right sign."""

from __future__ import annotations

import itertools
import math
import time
from typing import Any

import pytest

from drivesim.common.messages import ControlRequest, Controls, GearSelector, PlatformCommand, VehicleState
from drivesim.common.runtime import wait_until
from drivesim.services.cueing.base import GRAVITY, PlatformLimits
from drivesim.services.cueing.study import StudyParams

from ..conftest import Rig

pytestmark = pytest.mark.slow

COLLECT_S = 4.0


def _alive(bus: Any, service: str, instance: str) -> bool:
    return bool(bus.query("status", timeout_s=1.0, service=service, instance=instance).replies)


def test_physics_and_cueing_give_one_command_per_frame_with_pitch_following_the_acceleration(rig: Rig) -> None:
    rig.drivesim("run", "physics", "--set", "lockstep=false", "--set", "rate_hz=90")
    rig.drivesim("run", "cueing", "--instance", "study", "--set", "study={grade_gain = 0.0}")
    with rig.client() as bus:
        state_sub = bus.subscriber("vehicle_state", "queue")
        command_sub = bus.subscriber("platform_command", "queue", instance="study")
        controls = bus.publisher("controls")
        assert wait_until(lambda: _alive(bus, "physics", "main") and _alive(bus, "cueing", "study"), 30.0)

        states: dict[int, VehicleState] = {}
        commands: list[PlatformCommand] = []
        throttle = Controls(
            steering_wheel_angle=0.0,
            throttle=0.6,
            brake=0.0,
            throttle_raw=0.6,
            brake_raw=0.0,
            gear_selector=GearSelector.DRIVE,
            source="scripted",
        )
        moving_since: list[float] = []

        def drive_and_collect() -> bool:
            controls.put(throttle)  # the driver holds the throttle (physics holds the car without input)
            states.update((r.msg.frame, r.msg) for r in state_sub.drain())
            commands.extend(r.msg for r in command_sub.drain())
            if not moving_since and commands and any(s.speed > 0.5 for s in states.values()):
                moving_since.append(time.monotonic())
            return bool(moving_since) and time.monotonic() - moving_since[0] >= COLLECT_S

        assert wait_until(drive_and_collect, 40.0), f"{len(states)} states, {len(commands)} commands"
        cutoff = max(states)

        def answered_up_to_cutoff() -> bool:
            states.update((r.msg.frame, r.msg) for r in state_sub.drain())
            commands.extend(r.msg for r in command_sub.drain())
            return any(c.frame >= cutoff for c in commands)

        assert wait_until(answered_up_to_cutoff, 5.0)

        status = bus.query("status", timeout_s=2.0, service="cueing", instance="study").replies[0][1]
        assert status.detail["algorithm"] == "study" and status.detail["frames"] >= len(commands) - 5

        # A live switch over the bus lands at a frame boundary and does not jump.
        switched: list[PlatformCommand] = []
        request = ControlRequest(op="params.set", args={"algorithm": "classical", "term": 2})
        reply = bus.query("control", request, service="cueing", instance="study").replies[0][1]
        assert reply.ok, reply.error

        def switched_for_a_while() -> bool:
            controls.put(throttle)
            switched.extend(r.msg for r in command_sub.drain())
            return sum(c.algorithm == "classical" for c in switched) >= 45

        assert wait_until(switched_for_a_while, 10.0)

    command_frames = [c.frame for c in commands]
    assert len(command_frames) == len(set(command_frames)), "a frame was answered twice"
    assert set(command_frames) <= set(states), "a command carries a frame id physics never published"
    window = [f for f in states if min(command_frames) <= f <= cutoff]
    assert len(window) >= COLLECT_S * 90 * 0.9
    answered = set(command_frames) & set(window)
    assert len(answered) >= 0.99 * len(window), f"{len(answered)} of {len(window)} frames answered"
    assert all(c.instance == "study" and c.algorithm == "study" and c.term == 0 for c in commands)

    # The car sped up, and pitch followed: nose up, in proportion to a_x (grade off, the default pitch gain).
    pitch_limit = PlatformLimits.from_degrees().pitch
    gain = StudyParams().pitch_gain
    accelerating = [(states[c.frame], c.pose.pitch) for c in commands if states[c.frame].ax > 0.3]
    assert len(accelerating) >= 90, "the car hardly accelerated"
    assert max(s.speed for s in states.values()) > 3.0
    assert all(pitch > 0 for _s, pitch in accelerating)
    late = accelerating[len(accelerating) // 2 :]  # past any start-up blend
    for state, pitch in late:
        assert pitch == pytest.approx(pitch_limit.soft(gain * state.ax / GRAVITY), abs=math.radians(0.05))

    first = next(i for i, c in enumerate(switched) if c.algorithm == "classical")
    assert all(c.term == 2 for c in switched[first:]) and all(c.term == 0 for c in switched[:first])
    for before, after in itertools.pairwise(switched[max(first - 1, 0) :]):
        frames = after.frame - before.frame
        assert frames > 0 and abs(after.pose.pitch - before.pose.pitch) <= math.radians(3.0) / 90 * frames * 1.01

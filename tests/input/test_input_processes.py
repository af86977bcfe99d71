"""Physics and the input service's scripted driver as real processes on a real router."""

from __future__ import annotations

import time

import pytest

from drivesim.common.messages import Controls, VehicleState
from drivesim.common.runtime import wait_until

from ..conftest import Rig

pytestmark = pytest.mark.slow


def test_scripted_driver_drives_physics_off_the_hold_in_the_left_lane(rig: Rig) -> None:
    with rig.client() as bus:
        states = bus.subscriber("vehicle_state", "queue", maxlen=100_000)
        controls = bus.subscriber("controls", "queue", maxlen=100_000)
        feedback = bus.subscriber("wheel_feedback", "queue", maxlen=100_000)
        rig.drivesim("run", "physics")
        rig.drivesim("run", "input")
        seen: list[VehicleState] = []

        def moving() -> bool:
            seen.extend(item.msg for item in states.drain())
            return bool(seen) and seen[-1].speed > 3.0 and not seen[-1].held

        assert wait_until(moving, 30.0), seen[-1] if seen else "no vehicle_state at all"
        controls.drain()
        states.drain()
        # A measurement window: drive on for 12 s, collecting every controls message and frame.
        received: list[Controls] = []
        window: list[VehicleState] = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 12.0:
            controls.wait(0.1)
            received.extend(item.msg for item in controls.drain())
            window.extend(item.msg for item in states.drain())
        seen.extend(window)

    # At least one set of controls for every frame physics published (its rate is 90 Hz less
    # any frames a loaded machine made it skip).
    answered = {c.frame for c in received}
    assert len(window) > 12 * 60, f"physics published only {len(window)} frames in 12 s"
    assert sum(s.frame in answered for s in window) >= 0.98 * len(window)
    assert all(c.source == "scripted" and c.fault == "" for c in received), next(c.fault for c in received if c.fault)
    assert all(s.lane == 0 and not s.crashed and s.on_road for s in seen)
    assert seen[-1].speed > 12.0 and seen[-1].distance > 100.0
    # The controls answer the frames: most carry a frame id that physics published.
    frames = {s.frame for s in seen}
    assert sum(c.frame in frames for c in received) > 0.4 * len(received)
    fb = feedback.drain()
    assert fb and fb[-1].msg.magnitude > 0.0

"""The driver page's pose prediction, run in the page in headless Chromium: a car in a steady
100 m turn at 25 m/s, its states at 90 Hz as the viewer sends them (``state_json``); the pose the
page would draw at a display time is compared with the physics pose at that time, interpolated
from the states (the recording)."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from drivesim.common.messages import GearSelector, VehicleState
from drivesim.common.runtime import wait_until
from drivesim.services.viewer.access import AccessGuard, make_token
from drivesim.services.viewer.driver import DriverServer, scene_blob, state_json
from tests.viewer.browser import available, chromium

pytestmark = [pytest.mark.slow, pytest.mark.skipif(bool(available()), reason=available() or "ok")]

RADIUS, SPEED, SLIP = 100.0, 25.0, 0.02  # m, m/s, rad (a real car turns with a little sideslip)
RATE = 90.0
T0_NS = 1_800_000_000_000_000_000


def _turn(k: int) -> VehicleState:
    """Frame k of a steady left turn about the origin (exact kinematics)."""
    t = k / RATE
    omega = SPEED / RADIUS
    theta = omega * t
    zero: dict[str, Any] = dict(ax=0.0, ay=0.0, az=0.0, fx=0.0, fy=0.0, fz=9.81, road_pitch=0.0, road_roll=0.0)
    return VehicleState(
        frame=k, frame_start_ns=T0_NS + round(t * 1e9), stamp_ns=T0_NS + round(t * 1e9) + 300_000, sim_time=t,
        x=RADIUS * math.cos(theta), y=RADIUS * math.sin(theta), z=0.0, heading=theta + math.pi / 2 - SLIP,
        vx=SPEED * math.cos(SLIP), vy=SPEED * math.sin(SLIP), yaw_rate=omega, speed=SPEED, gear=3,
        gear_selector=GearSelector.DRIVE, engine_rpm=3000.0, distance=0.0, lateral_offset=0.0, lane=1, lap=0,
        lap_time=t, on_road=True, held=False, crashed=False, steer_angle=0.05, throttle=0.3, brake=0.0, **zero,
    )  # fmt: skip


@pytest.fixture(scope="module")
def page() -> Iterator[Any]:
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=float)
    blob = scene_blob(tri, np.full((3, 3), 128), np.array([[0, 1, 2]]), {"ground_z": 0.0, "start": [0, 0, 0, 0]})
    server = DriverServer("127.0.0.1", 0, blob, {}, AccessGuard(make_token(), False, open_reads=True))
    server.start()
    try:
        with chromium(320, 240) as opened:
            browser: Any = opened
            browser.get(server.url)
            assert wait_until(
                lambda: browser.execute_script("return !!(window.drivesim && window.drivesim.predictPose)"), 30
            )
            yield browser
    finally:
        server.stop()


def _truth(states: list[VehicleState], t_ns: float) -> tuple[float, float, float]:
    """The physics pose at wall time t, interpolated from the recorded states."""
    times = np.array([s.frame_start_ns for s in states], dtype=float)
    i = int(np.searchsorted(times, t_ns)) - 1
    a, b = states[i], states[i + 1]
    w = (t_ns - times[i]) / (times[i + 1] - times[i])
    return (a.x + w * (b.x - a.x), a.y + w * (b.y - a.y), a.heading + w * (b.heading - a.heading))


def test_page_predicts_a_steady_turn_to_the_display_time(page: Any) -> None:
    states = [_turn(k) for k in range(0, 200)]
    sent = [json.loads(state_json(s)) for s in states]  # what the page receives
    pos_err, head_err, stale_err = [], [], []
    for k in range(10, 180, 7):
        for ahead_ms in (1.0, 4.0, 8.0, 1000 / RATE, 15.0, 22.0, 30.0):
            got = page.execute_script("return window.drivesim.predictPose(arguments[0], arguments[1])", sent[k],
                                      ahead_ms / 1000)  # fmt: skip
            x, y, h = _truth(states, states[k].frame_start_ns + ahead_ms * 1e6)
            pos_err.append(math.hypot(got["x"] - x, got["y"] - y))
            head_err.append(abs(math.degrees(got["h"] - h)))
            if ahead_ms == 1000 / RATE:  # drawing the newest state as it is, one frame later
                stale_err.append(math.hypot(states[k].x - x, states[k].y - y))
    assert max(pos_err) < 0.02, f"predicted pose off by {max(pos_err) * 100:.2f} cm"
    assert max(head_err) < 0.05, f"predicted heading off by {max(head_err):.3f}°"
    # Without prediction the picture is a frame's travel behind: 25 m/s / 90 Hz ≈ 28 cm.
    assert min(stale_err) == pytest.approx(SPEED / RATE, rel=0.02)

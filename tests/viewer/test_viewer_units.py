"""The viewer's parts without a browser: track geometry, pose conventions, the skew meter, and
the driver view's server over a real websocket."""

from __future__ import annotations

import json
import math
import urllib.request

import numpy as np
import pytest

from drivesim.common.messages import GearSelector, VehicleState
from drivesim.common.runtime import wait_until
from drivesim.services.physics.track import study_track
from drivesim.services.viewer.driver import DriverServer, scene_blob
from drivesim.services.viewer.scene import COLOURS, Part, TrackScene, build_track_scene, flatten, quat_wxyz, rotate
from drivesim.services.viewer.skew import SkewMeter


@pytest.fixture(scope="module")
def scene() -> TrackScene:
    return build_track_scene(study_track())


def test_the_road_lies_on_the_track_with_its_lanes_and_barriers(scene: TrackScene) -> None:
    track = study_track()
    road = scene.parts["asphalt"].vertices
    # Every asphalt vertex is inside the lanes of the nearest centreline point, at road height.
    for v in road[:: max(1, len(road) // 400)]:
        pos = track.project(float(v[0]), float(v[1]))
        assert (
            -track.lane_count * track.lane_width / 2 - 1e-3
            <= pos.lateral_offset
            <= track.lane_count * track.lane_width / 2 + 1e-3
        )
        assert abs(float(v[2]) - pos.z) < 0.05
    barrier = scene.parts["barrier"].vertices
    offsets = {round(track.project(float(v[0]), float(v[1])).lateral_offset, 1) for v in barrier[::997]}
    assert offsets <= {round(track.barrier_left, 1), round(track.barrier_right, 1)}
    heights = barrier[:, 2] - np.array([track.project(float(v[0]), float(v[1])).z for v in barrier])
    assert heights.max() == pytest.approx(0.75, abs=0.05)
    heights_along = [track.at(float(s)).z for s in range(0, int(track.length), 10)]
    assert float(road[:, 2].max() - road[:, 2].min()) == pytest.approx(max(heights_along) - min(heights_along), abs=0.5)
    # Markings: two solid edge lines and dashed lane lines (3 m of paint every 12 m).
    marking_area = _area(scene.parts["marking"])
    lap = track.length
    expected = 0.15 * lap * (2 + (track.lane_count - 1) * 3 / 12)
    assert marking_area == pytest.approx(expected, rel=0.05)
    assert "start_light" in scene.parts and "start_dark" in scene.parts and "gantry" in scene.parts


def _area(part: Part) -> float:
    v = part.vertices.astype(float)
    a, b, c = v[part.faces[:, 0]], v[part.faces[:, 1]], v[part.faces[:, 2]]
    return float(np.linalg.norm(np.cross(b - a, c - a), axis=1).sum() / 2)


def test_flattened_mesh_keeps_every_triangle_and_colour(scene: TrackScene) -> None:
    positions, colours, faces = flatten(scene)
    assert len(positions) == len(colours) == sum(len(p.vertices) for p in scene.parts.values())
    assert len(faces) == sum(len(p.faces) for p in scene.parts.values())
    assert faces.max() == len(positions) - 1
    assert {tuple(c) for c in np.unique(colours, axis=0)} == {COLOURS[m] for m in scene.parts}


@pytest.mark.parametrize(
    ("yaw", "pitch", "roll", "v", "expected"),
    [
        (
            0.0,
            math.radians(10),
            0.0,
            (1, 0, 0),
            (math.cos(math.radians(10)), 0.0, math.sin(math.radians(10))),
        ),  # nose up
        (
            0.0,
            0.0,
            math.radians(10),
            (0, 1, 0),
            (0.0, math.cos(math.radians(10)), math.sin(math.radians(10))),
        ),  # right down
        (math.pi / 2, 0.0, 0.0, (1, 0, 0), (0.0, 1.0, 0.0)),  # heading north
    ],
)
def test_pose_conventions(yaw: float, pitch: float, roll: float, v: tuple[float, float, float],
                          expected: tuple[float, float, float]) -> None:  # fmt: skip
    assert rotate(quat_wxyz(yaw, pitch, roll), v) == pytest.approx(expected, abs=1e-12)


def test_skew_meter_matches_draws_to_serial_writes() -> None:
    m = SkewMeter()
    ms = 1_000_000
    for k in range(100):
        m.add_write(k, 1_000 * ms + k * 11 * ms)  # frame k written at 1000 + 11 k ms
        m.add_write(k, 1_000 * ms + k * 11 * ms)  # repeats are ignored
    m.add_drawn(50, 1_000 * ms + 50 * 11 * ms + 25 * ms)  # drawn 25 ms after its write: 2 newer frames written
    m.add_drawn(99, 1_000 * ms + 99 * 11 * ms + 30 * ms)  # after the newest write: waits for the log
    got = m.process(now_wall_ns=1_000 * ms + 99 * 11 * ms + 31 * ms)
    assert [(s.frame, s.frames, s.ms) for s in got] == [(50, 2, pytest.approx(25.0))]
    m.add_write(100, 1_000 * ms + 100 * 11 * ms)
    m.add_write(101, 1_000 * ms + 101 * 11 * ms)
    m.add_write(102, 1_000 * ms + 102 * 11 * ms)
    got = m.process(now_wall_ns=1_000 * ms + 102 * 11 * ms)
    assert [(s.frame, s.frames, s.ms) for s in got] == [(99, 2, pytest.approx(30.0))]
    summary = m.summary()
    assert summary["samples"] == 2 and summary["frames_p50"] == 2 and summary["ms_p99"] == pytest.approx(30.0)
    # A draw while nothing is written (seat parked) gives no sample.
    m.add_drawn(500, 1_000 * ms + 500 * 11 * ms)
    assert m.process(now_wall_ns=1_000 * ms + 600 * 11 * ms) == [] and m.unmatched == 1


def _state(frame: int) -> VehicleState:
    return VehicleState(
        frame=frame, sim_time=frame / 90, x=1.0, y=2.0, z=0.5, heading=0.1, vx=20, vy=0, ax=0, ay=0, az=0, fx=0,
        fy=0, fz=9.81, yaw_rate=0, speed=20, gear=4, gear_selector=GearSelector.DRIVE, engine_rpm=2000,
        road_pitch=0.01, road_roll=0, distance=5, lateral_offset=5.4, lane=0, lap=0, lap_time=1.0, on_road=True,
        held=False, crashed=False, steer_angle=0, throttle=0.3, brake=0,
    )  # fmt: skip


def test_driver_server_serves_the_page_and_scene_pushes_states_and_takes_reports(scene: TrackScene) -> None:
    from websockets.sync.client import connect

    positions, colours, faces = flatten(scene)
    blob = scene_blob(positions, colours, faces, {"ground_z": scene.ground_z})
    server = DriverServer("127.0.0.1", 0, blob, {"fov_deg": 50.0})
    server.start()
    try:
        page = urllib.request.urlopen(server.url, timeout=5).read().decode()
        assert '"fov_deg": 50.0' in page and "webgl2" in page
        got = urllib.request.urlopen(server.url + "/scene.bin", timeout=5).read()
        head_len = int.from_bytes(got[:4], "little")
        meta = json.loads(got[4 : 4 + head_len])
        assert meta["vertices"] == len(positions) and meta["indices"] == faces.size and len(got) == len(blob)
        server.offer(_state(1))  # no page yet: dropped at once
        assert server.offered == 0
        with connect(f"ws://127.0.0.1:{server.port}/driver/ws") as ws:
            assert wait_until(lambda: server.clients == 1, 5.0)
            for k in range(2, 50):
                server.offer(_state(k))
            newest = -1
            while newest < 49:
                newest = json.loads(ws.recv(timeout=5))["f"]  # frames may be skipped, never reordered
            ws.send(json.dumps({"drawn": 49, "t": 1.7e12}))
            ws.send("not json")
            assert wait_until(lambda: len(server.reports) == 1 and server.bad_reports == 1, 5.0)
        (report,) = server.take_reports()
        assert report.frame == 49 and report.drawn_ns == int(1.7e18)
        assert wait_until(lambda: server.clients == 0, 5.0)
    finally:
        server.stop()

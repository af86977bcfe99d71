"""The driver view in an emulated headset: headless Chromium with IWER's Quest 3 (npm ``iwer``,
injected by the test before the page's scripts; the product loads nothing of it), while the rig
drives: router, physics, the scripted driver and the viewer, each its own process. The test
plays the platform and the experiment: it publishes ``platform/state`` (the seat's delivered
pose) and ``experiment/state`` (an SSQ being asked, the session's end) on the bus, so the pose
the page must take out is known exactly.

Screenshots land in $DRIVESIM_SCREENSHOTS (default: the test's temporary folder)."""

from __future__ import annotations

import math
import os
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivesim.common.bus import Bus
from drivesim.common.messages import (
    ControlRequest,
    ExperimentPhaseKind,
    ExperimentState,
    PlatformMode,
    PlatformState,
    Pose,
    XrFrames,
)
from drivesim.common.runtime import wait_until
from drivesim.services.launcher import wait_for_tcp
from tests.conftest import Rig, free_port
from tests.viewer.browser import available, chromium, iwer_available, viewer_urls

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(bool(available() or iwer_available()), reason=available() or iwer_available() or "ok"),
]

XR_SECONDS = 60.0
PIVOT_FROM_EYE = (-0.2, 0.1, -0.8)  # body frame: off-centre on purpose, so a wrong pivot shows
# XR axes in the body frame (body x = −XR z, body y = −XR x, body z = XR y), from the WebXR spec.
BODY_FROM_XR = np.array([[0, 0, -1], [-1, 0, 0], [0, 1, 0]], dtype=float)


@dataclass
class Stack:
    rig: Rig
    bus: Bus
    driver_url: str
    shots: Path


class SeatPublisher:
    """The test as the platform: publishes a delivered pose at 90 Hz from its own thread."""

    def __init__(self, bus: Bus) -> None:
        self._pub = bus.publisher("platform_state")
        self.pitch = 0.0
        self.roll = 0.0
        self.frame = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(1 / 90):
            self.frame += 1
            pose = Pose(pitch=self.pitch, roll=self.roll, yaw=0.0)
            self._pub.put(
                PlatformState(
                    frame=self.frame, mode=PlatformMode.ACTIVE, commanded=pose, limited=pose, delivered=pose,
                    motor_targets=(512, 512, 512), motor_feedback=(512, 512, 512), faults=[],
                    write_stamp_ns=time.time_ns(), command_frame=self.frame,
                )
            )  # fmt: skip

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


def _experiment(**changes: Any) -> ExperimentState:
    fields: dict[str, Any] = dict(
        session="T-xr", participant="T", protocol="test", phase="drive", kind=ExperimentPhaseKind.DRIVE, step=1,
        steps=3, trial=1, trials=1, phase_elapsed_s=0.0, phase_duration_s=0.0, exposure_s=1.0, car="drive",
        platform="drive", waiting_for="", administration=1, ssq_item=0, fms_due=False, fms=-1, crashes=0,
        lap_times=[], warnings=0,
    )  # fmt: skip
    fields.update(changes)
    return ExperimentState(**fields)


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    tmp = tmp_path_factory.mktemp("viewer-xr")
    shots = Path(os.environ.get("DRIVESIM_SCREENSHOTS") or tmp)
    shots.mkdir(parents=True, exist_ok=True)
    rig = Rig(name=f"t{uuid.uuid4().hex[:10]}", router=f"tcp/127.0.0.1:{free_port()}")
    rig.drivesim("router")
    try:
        assert wait_for_tcp(rig.router, 15.0), "the router did not start"
        rig.drivesim("run", "physics")
        rig.drivesim("run", "input")  # the scripted driver
        pivot = ", ".join(str(v) for v in PIVOT_FROM_EYE)
        rig.drivesim("run", "viewer", "--set", "port=0", "--set", "driver_port=0", "--set", f"pivot_from_eye=[{pivot}]")
        with rig.client() as bus:
            state = bus.subscriber("vehicle_state", "latest")
            assert wait_until(lambda: (s := state.latest()) is not None and s.msg.speed > 3.0, 60.0), "no driving"
            assert wait_until(lambda: bool(bus.query("status", timeout_s=1.0, service="viewer").replies), 30.0)
            yield Stack(rig, bus, viewer_urls(bus)["driver_url"], shots)
    finally:
        rig.stop_all()


@pytest.fixture(scope="module")
def seat(stack: Stack) -> Iterator[SeatPublisher]:
    pub = SeatPublisher(stack.bus)
    yield pub
    pub.close()


@pytest.fixture()
def browser(stack: Stack) -> Iterator[Any]:
    # Small by default (software GL draws every pixel twice); DRIVESIM_XR_WINDOW=1280x720 for the docs' pictures.
    width, height = (int(v) for v in os.environ.get("DRIVESIM_XR_WINDOW", "640x360").split("x"))
    with chromium(width, height, headset=True) as driver:
        yield driver


def _xr(browser: Any) -> dict[str, Any]:
    return dict(browser.execute_script("return window.drivesim.xr"))


def _enter_vr(browser: Any, url: str) -> None:
    """Open the page and enter VR with its own button (a real click, as a driver would)."""
    browser.get(url)
    assert wait_until(lambda: _xr(browser)["supported"] and browser.find_element("id", "vr").is_displayed(), 30.0)
    assert wait_until(lambda: browser.execute_script("return window.drivesim.sceneReady"), 60.0)
    browser.find_element("id", "vr").click()
    assert wait_until(lambda: (x := _xr(browser))["active"] and x["drawnFrames"] > 3, 60.0), _xr(browser)


def _exit_vr(browser: Any) -> None:
    browser.find_element("id", "vr").click()
    assert wait_until(lambda: not _xr(browser)["active"], 10.0)


@pytest.mark.timeout(400)
def test_headset_draws_both_eyes_every_xr_frame_and_reports_each(
    stack: Stack, seat: SeatPublisher, browser: Any
) -> None:
    frames = stack.bus.subscriber("xr_frames", "queue", maxlen=100_000)  # the recorded key
    try:
        _enter_vr(browser, stack.driver_url)
        xr = _xr(browser)
        assert xr["space"] in ("local", "local-floor")
        # The page asked for the headset's highest rate (IWER's Quest 3: 72, 80, 90, 120 Hz).
        assert xr["supportedFrameRates"] and xr["frameRate"] == max(xr["supportedFrameRates"]), xr
        reports: list[XrFrames] = []
        wheel_shot = False
        start = time.monotonic()
        while time.monotonic() - start < XR_SECONDS:
            reports += [item.msg for item in frames.drain()]
            last = _xr(browser)["last"]
            if not wheel_shot and last and abs(last["state"].get("sw", 0.0)) > 0.05:
                browser.save_screenshot(str(stack.shots / "driver-xr-stereo.png"))  # both eyes, the wheel turned
                wheel_shot = True
            time.sleep(0.5)
        page = _xr(browser)

        def all_in() -> bool:
            reports.extend(i.msg for i in frames.drain())
            return _covered(reports) >= page["frames"] - 5

        assert wait_until(all_in, 10.0)
    finally:
        frames.close()
    n = np.concatenate([r.xr_frame for r in reports])
    drawn = np.concatenate([r.drawn for r in reports])
    newest = np.concatenate([r.newest for r in reports])
    views = np.concatenate([r.views for r in reports])
    # Every XR frame the session delivered was reported (the counter has no gaps), in the 60 s
    # at the browser's own cadence (headless, software GL: whatever the emulated rate).
    assert np.array_equal(np.sort(n), np.arange(n.min(), n.max() + 1)), "XR frames without a report"
    assert n.min() == 0 and len(n) >= page["frames"] - 5
    shown = np.concatenate([r.display_ns for r in reports])
    seconds = (shown.max() - shown.min()) / 1e9
    assert seconds >= XR_SECONDS * 0.9, seconds
    assert np.mean(drawn >= 0) >= 0.99, f"{np.mean(drawn >= 0):.4f} of {len(n)} XR frames drawn"
    assert set(views[drawn >= 0].tolist()) == {2}, "a drawn frame without both eyes"
    # The picture is never older than the newest vehicle state the page had when the frame began.
    assert np.all(drawn[drawn >= 0] >= newest[drawn >= 0])
    assert len(set(drawn[drawn >= 0].tolist())) > seconds, "the physics frames drawn did not advance"
    # The seat pose the page had is in every report once the seat publishes; compensation recorded.
    assert {r.compensation for r in reports} == {"off"}
    assert list(reports[-1].pivot_from_eye) == pytest.approx(PIVOT_FROM_EYE)
    assert max(reports[-1].seat_frame) > 0
    status = stack.bus.query("status", service="viewer").replies[0][1].detail["xr"]
    assert status["frames"] >= len(n) - 5 and status["drawn_percent"] >= 99.0 and status["stale"] == 0, status
    assert wheel_shot, "the scripted driver never turned the wheel"


def _covered(reports: list[XrFrames]) -> int:
    return sum(len(r.xr_frame) for r in reports)


def _rotation(pitch: float, roll: float) -> np.ndarray:
    """The seat's attitude in the body frame, Rz(yaw)·Ry(−pitch)·Rx(roll) (docs/renderer-contract.md)."""
    cp, sp, cr, sr = math.cos(-pitch), math.sin(-pitch), math.cos(roll), math.sin(roll)
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return ry @ rx


def _quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    w = math.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    return ((r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w), w)


def _ride_the_seat(browser: Any, pitch: float, roll: float) -> None:
    """Put the emulated head where a still head on the tilted seat is, in room-fixed tracking:
    turned by the seat's rotation about the platform's rotation centre."""
    r_xr = BODY_FROM_XR.T @ _rotation(pitch, roll) @ BODY_FROM_XR
    c = BODY_FROM_XR.T @ np.array(PIVOT_FROM_EYE)
    shift = c - r_xr @ c
    head = np.array([0.0, 1.6, 0.0]) + shift  # IWER's head starts at (0, 1.6, 0): the 'local' origin
    x, y, z, w = _quaternion(r_xr)
    browser.execute_script(
        f"window.__iwer.position.set({head[0]}, {head[1]}, {head[2]});window.__iwer.quaternion.set({x}, {y}, {z}, {w});"
    )


def _horizon(browser: Any, seat_frame_after: int) -> tuple[float, float]:
    """Roll and pitch (deg) of the car's level in the left eye, from the view matrix the page drew
    with in a frame that began after the seat's and the head's change."""
    frame_after = _xr(browser)["frames"] + 2

    def fresh() -> bool:
        last = _xr(browser)["last"]
        return bool(last and last["seat"] and last["seat"]["f"] > seat_frame_after and last["n"] > frame_after)

    assert wait_until(fresh, 30.0)
    last = _xr(browser)["last"]
    m = np.array(last["views"][0]["eyeFromCar"]).reshape(4, 4).T  # column-major
    forward, left = m[:3, 0], m[:3, 1]  # the car's x and y axes seen from the eye (x right, y up, −z ahead)
    roll = math.degrees(math.atan2(left[1], -left[0]))  # > 0: the horizon's left side up
    pitch = math.degrees(math.asin(forward[1]))  # > 0: the horizon above the eye's level
    return roll, pitch


@pytest.mark.timeout(300)
def test_motion_compensation_keeps_the_horizon_level_on_a_tilted_seat(
    stack: Stack, seat: SeatPublisher, browser: Any
) -> None:
    roll, pitch = math.radians(5.0), math.radians(-3.0)  # right side down, nose down
    for mode in ("on", "off"):
        seat.roll, seat.pitch = 0.0, 0.0
        sep = "&" if "?" in stack.driver_url else "?"  # the address carries the operator token
        _enter_vr(browser, f"{stack.driver_url}{sep}compensation={mode}")
        level = _horizon(browser, seat.frame)
        assert abs(level[0]) < 0.2 and abs(level[1]) < 0.2, level  # a level seat, a level head
        seat.roll, seat.pitch = roll, pitch
        _ride_the_seat(browser, pitch, roll)
        tilted = _horizon(browser, seat.frame)
        assert _xr(browser)["last"]["compensation"] == mode
        if mode == "on":
            assert abs(tilted[0]) < 0.2 and abs(tilted[1]) < 0.2, tilted  # the car stays level on the seat
        else:
            # The head rolled right side down sees the horizon's left side drop by the seat's 5°, and
            # pitched down by 3° sees it rise by 3°.
            assert tilted[0] == pytest.approx(-5.0, abs=0.2) and tilted[1] == pytest.approx(3.0, abs=0.2), tilted
        _exit_vr(browser)
        _ride_the_seat(browser, 0.0, 0.0)
    seat.roll, seat.pitch = 0.0, 0.0


@pytest.mark.timeout(300)
def test_headset_shows_the_ssq_question_and_fades_on_reset_and_at_the_end(
    stack: Stack, seat: SeatPublisher, browser: Any
) -> None:
    pub = stack.bus.publisher("experiment_state")
    try:
        _enter_vr(browser, stack.driver_url)
        pub.put(_experiment(waiting_for="ssq", kind=ExperimentPhaseKind.QUESTIONNAIRE, ssq_item=3))
        study = lambda: browser.execute_script("return window.drivesim.study") or {}  # noqa: E731
        assert wait_until(lambda: study().get("ssq") == "Headache", 15.0), study()
        assert wait_until(lambda: _xr(browser)["last"]["state"]["f"] > 0, 10.0)
        browser.save_screenshot(str(stack.shots / "driver-xr-ssq.png"))
        pub.put(_experiment())
        assert wait_until(lambda: study().get("ssq") == "", 15.0)
        # A reset of the car: the picture goes black and comes back.
        res = stack.bus.query("control", ControlRequest(op="reset", args={}, origin="test"), service="physics")
        assert res.replies and res.replies[0][1].ok, res.replies
        assert wait_until(lambda: _xr(browser)["fadeMax"] >= 0.99, 10.0), str(study())  # black
        assert wait_until(lambda: _xr(browser)["last"]["fade"] == 0, 10.0, interval_s=0.05)
        # The end of the session: black, and it stays black.
        pub.put(_experiment(kind=ExperimentPhaseKind.FINISHED, phase="finished"))
        assert wait_until(lambda: _xr(browser)["last"]["fade"] >= 1.0, 15.0)
        time.sleep(1.0)  # not a wait for anything: it must still be black a second later
        assert _xr(browser)["last"]["fade"] >= 1.0
        pub.put(_experiment())
    finally:
        pub.close()

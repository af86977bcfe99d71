"""The viewer in headless Chromium while the whole stack drives: router, physics, the scripted
driver, cueing, the SMC3 emulator, the platform and the viewer, each its own process.

Screenshots land in $DRIVESIM_SCREENSHOTS (default: the test's temporary folder)."""

from __future__ import annotations

import os
import re
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivesim.common.bus import Bus
from drivesim.common.messages import OperatorAction, PlatformMode
from drivesim.common.runtime import wait_until
from drivesim.services.launcher import wait_for_tcp
from tests.conftest import Rig, free_port
from tests.support.arming import arm_until_active
from tests.viewer.browser import available, chromium, same_page, viewer_urls

pytestmark = [pytest.mark.slow, pytest.mark.skipif(bool(available()), reason=available() or "ok")]


@dataclass
class Stack:
    rig: Rig
    bus: Bus
    operator_url: str
    driver_url: str
    shots: Path


def _status(bus: Bus, service: str, instance: str = "main") -> Any:
    res = bus.query("status", timeout_s=1.0, service=service, instance=instance)
    return res.replies[0][1] if res.replies else None


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    tmp = tmp_path_factory.mktemp("viewer")
    shots = Path(os.environ.get("DRIVESIM_SCREENSHOTS") or tmp)
    shots.mkdir(parents=True, exist_ok=True)
    rig = Rig(name=f"t{uuid.uuid4().hex[:10]}", router=f"tcp/127.0.0.1:{free_port()}")
    rig.drivesim("router")
    try:
        assert wait_for_tcp(rig.router, 15.0), "the router did not start"
        link = tmp / "smc3"
        rig.drivesim("run", "emulator", "--set", f'link="{link}"')
        # The longest watchdog the platform allows: these tests are of the page's buttons, and
        # Chromium drawing in software on the same two cores stalls the chain past 100 ms.
        rig.drivesim("run", "platform", "--set", f'serial_port="{link}"', "--set", "watchdog_ms=200")
        rig.drivesim("run", "physics")
        rig.drivesim("run", "input")  # the scripted driver
        rig.drivesim("run", "cueing", "--instance", "study")
        rig.drivesim("run", "viewer", "--set", "port=0", "--set", "driver_port=0")
        with rig.client() as bus:
            state = bus.subscriber("vehicle_state", "latest")
            assert wait_until(lambda: (s := state.latest()) is not None and s.msg.speed > 3.0, 60.0), "no driving"
            assert wait_until(lambda: _status(bus, "viewer") is not None, 30.0), "the viewer did not come up"
            urls = viewer_urls(bus)  # with the operator token
            yield Stack(rig, bus, urls["operator_url"], urls["driver_url"], shots)
    finally:
        rig.stop_all()


@pytest.fixture(scope="module")
def browser(stack: Stack) -> Iterator[Any]:
    with chromium(1280, 720) as driver:
        yield driver


def _open_operator(browser: Any, stack: Stack) -> None:
    if not same_page(browser.current_url, stack.operator_url):
        browser.get(stack.operator_url)
    assert wait_until(lambda: "mode:" in _text(browser) and "lap time" in _text(browser), 45.0), _text(browser)[:500]
    # Headless Chromium renders WebGL in software; viser says so in a notification. Close it.
    for close in browser.find_elements("css selector", ".mantine-Notification-closeButton"):
        close.click()


def _text(browser: Any) -> str:
    try:
        return str(browser.execute_script("return document.body.innerText"))
    except Exception:
        return ""


def _button(browser: Any, label: str) -> Any:
    found = browser.find_elements("xpath", f"//button[normalize-space(.)='{label}']")
    assert found, f"no {label} button on the page"
    return found[0]


def _platform(stack: Stack) -> Any:
    sub = stack.bus.subscriber("platform_state", "latest")
    try:
        assert wait_until(lambda: sub.latest() is not None, 10.0)
        item = sub.latest()
        assert item is not None
        return item.msg
    finally:
        sub.close()


def _wait_mode(stack: Stack, modes: set[PlatformMode], timeout_s: float) -> bool:
    sub = stack.bus.subscriber("platform_state", "latest")
    try:
        return wait_until(lambda: (s := sub.latest()) is not None and s.msg.mode in modes, timeout_s)
    finally:
        sub.close()


def _click_until(browser: Any, stack: Stack, label: str, action: str, timeout_s: float) -> OperatorAction:
    """Click a button until the service it commands accepts (arm refuses until the link is up)."""
    actions = stack.bus.subscriber("operator_actions", "queue")
    outcomes: list[OperatorAction] = []
    try:

        def accepted() -> bool:
            _button(browser, label).click()
            got = actions.wait_for(lambda a: a.action == action, 5.0)
            if got is not None:
                outcomes.append(got)
            return got is not None and got.ok

        assert wait_until(accepted, timeout_s, interval_s=0.5), [(a.ok, a.error) for a in outcomes]
        return outcomes[-1]
    finally:
        actions.close()


def _pixels(path: Path) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB")).astype(int)


def _share(rgb: np.ndarray, colour: tuple[int, int, int], tol: int = 40) -> float:
    return float(np.mean(np.all(np.abs(rgb - np.array(colour)) <= tol, axis=-1)))


def _arm(browser: Any, stack: Stack) -> None:
    """ARM from the page; a latched fault or e-stop (this shared machine's pty can time out a write)
    is cleared with RESET first, as an operator would."""
    _open_operator(browser, stack)
    actions = stack.bus.subscriber("operator_actions", "queue")
    outcomes: list[OperatorAction] = []
    try:

        def armed() -> bool:
            st = _platform(stack)
            if st.mode is PlatformMode.ACTIVE:
                return True
            if st.mode in (PlatformMode.ESTOP, PlatformMode.FAULT) or st.faults:
                _button(browser, "RESET").click()
                actions.wait_for(lambda a: a.action == "reset", 5.0)
            _button(browser, "ARM").click()
            got = actions.wait_for(lambda a: a.action == "arm", 5.0)
            if got is not None:
                outcomes.append(got)
                assert got.service == "platform" and got.op == "arm" and got.client.startswith("operator/")
            return got is not None and got.ok and _wait_mode(stack, {PlatformMode.ACTIVE}, 10.0)

        # Headless Chromium draws in software on the same two cores: the chain can stall past the
        # watchdog and the seat parks (as it must), so arming may take several rounds.
        assert wait_until(armed, 150.0, interval_s=0.5), [(a.ok, a.error) for a in outcomes]
    finally:
        actions.close()


@pytest.mark.timeout(600)  # may re-arm a seat the load parked
def test_driver_view_draws_frames_from_the_seat_and_reports_them(stack: Stack, browser: Any) -> None:
    # First in the module, armed over the bus: the operator page is opened once, by the tests after.
    arm_until_active(stack.bus, 150.0, reset_latched=True)
    stack.bus.query("control", _req("skew", reset=True), service="viewer", instance="main")
    browser.get(stack.driver_url)
    drawn: list[int] = []

    def drawing() -> bool:
        info = browser.execute_script("return window.drivesim")
        drawn.append(int(info["lastDrawn"]))
        return info["sceneReady"] and len({d for d in drawn if d >= 0}) >= 5

    assert wait_until(drawing, 30.0, interval_s=0.2), drawn

    def skew_measured() -> bool:
        res = stack.bus.query("control", _req("skew"), service="viewer", instance="main").replies
        return bool(res) and res[0][1].result["summary"]["samples"] >= 5

    # The skew needs frames written to the seat: arm it again if the load let the watchdog park it.
    arm_until_active(stack.bus, 150.0, reset_latched=True)
    assert wait_until(skew_measured, 90.0, interval_s=0.5)
    summary = (
        stack.bus.query("control", _req("skew"), service="viewer", instance="main").replies[0][1].result["summary"]
    )
    # The picture trails the seat by a handful of frames at most (software rendering is slow).
    assert -2 <= summary["frames_p50"] <= 60, summary
    assert 0.0 <= summary["ms_p50"] < 1000.0, summary
    shot = stack.shots / "driver-view.png"
    browser.save_screenshot(str(shot))
    rgb = _pixels(shot)
    h = rgb.shape[0]
    assert _share(rgb[: h // 4], (158, 199, 240), 30) > 0.8, "no sky at the top"
    assert _share(rgb[h // 2 : int(h * 0.8)], (68, 68, 74), 30) > 0.15, "no road ahead"


@pytest.mark.timeout(600)  # may re-arm a seat the load faulted or parked
def test_operator_view_shows_the_track_the_car_and_the_seat_while_it_drives(stack: Stack, browser: Any) -> None:
    _arm(browser, stack)
    sub = stack.bus.subscriber("platform_state", "latest")

    def seat_moves() -> bool:
        s = sub.latest()
        if s is not None and s.msg.mode not in (PlatformMode.ACTIVE, PlatformMode.SOFT_START):
            # The software renderer's load can starve the feedback or the chain: the seat faults
            # or parks, as it must. Reset and re-arm from the page, as an operator would.
            _arm(browser, stack)
            return False
        return s is not None and abs(s.msg.delivered.roll) + abs(s.msg.delivered.pitch) > 0.01

    # Wait until the seat visibly moves (the cue of the scripted driver's curves and throttle).
    assert wait_until(seat_moves, 200.0, interval_s=0.2), _platform(stack).mode
    frames: list[int] = []

    def frame_advances() -> bool:
        text = _text(browser)
        if "frame " in text:
            frames.append(int(text.split("frame ", 1)[1].split()[0]))
        return len(set(frames)) >= 3

    assert wait_until(frame_advances, 20.0, interval_s=0.3), frames
    text = _text(browser)
    # The mode shown is the platform's (this shared machine's load can let the watchdog park the seat).
    assert f"mode: {_platform(stack).mode.value.upper()}" in text and "following study" in text, text[:600]
    assert re.search(r"lap \d+ · lap time", text), text[:600]  # the shared stack may be past lap 1
    shot = stack.shots / "operator-view.png"
    browser.save_screenshot(str(shot))
    rgb = _pixels(shot)
    scene = rgb[:, : int(rgb.shape[1] * 0.68)]  # the 3D view, left of the control panel
    r, g, b = scene[..., 0], scene[..., 1], scene[..., 2]
    assert np.mean((r > 120) & (g < 80) & (b < 90)) > 0.001, "the car (red) is not in view"
    assert np.mean((abs(r - g) < 12) & (abs(g - b) < 14) & (r > 35) & (r < 150)) > 0.05, "no road surface in view"
    assert np.mean((b > 140) & (r < 110) & (b - r > 60)) > 0.001, "the delivered seat (blue) is not in view"
    assert np.mean((r > 170) & (g > 80) & (g < 190) & (b < 100)) > 0.0005, "the commanded seat (orange) is not in view"
    assert np.mean((b > 200) & (g > 170) & (r > 140) & (b > r + 15)) > 0.05, "no sky"


@pytest.mark.timeout(600)  # arming rounds on a machine whose cores the software renderer takes
def test_park_button_parks_the_seat_on_the_emulator(stack: Stack, browser: Any) -> None:
    actions = stack.bus.subscriber("operator_actions", "queue")
    outcomes: list[OperatorAction] = []

    def parked_by_the_button() -> bool:
        _arm(browser, stack)
        _button(browser, "PARK").click()
        got = actions.wait_for(lambda a: a.action == "park", 5.0)
        if got is not None:
            outcomes.append(got)
        return got is not None and got.ok  # refused only if the watchdog parked the seat first

    assert wait_until(parked_by_the_button, 150.0, interval_s=0.5), [(a.ok, a.error) for a in outcomes]
    assert outcomes[-1].op == "disarm" and outcomes[-1].service == "platform"
    actions.close()
    assert _wait_mode(stack, {PlatformMode.PARKED}, 20.0), _platform(stack).mode
    state = _platform(stack)
    assert max(abs(state.delivered.pitch), abs(state.delivered.roll), abs(state.delivered.yaw)) < 0.01

    def emulator_level() -> bool:
        st = _status(stack.bus, "emulator")
        return st is not None and all(abs(p - 512) <= 8 for p in st.detail["positions"])

    assert wait_until(emulator_level, 10.0), _status(stack.bus, "emulator").detail["positions"]
    assert wait_until(lambda: "mode: PARKED" in _text(browser), 10.0)


def test_estop_button_latches(stack: Stack, browser: Any) -> None:
    if _platform(stack).mode is not PlatformMode.ACTIVE:
        _arm(browser, stack)
    else:
        _open_operator(browser, stack)
    _click_until(browser, stack, "E-STOP", "estop", 10.0)
    assert _wait_mode(stack, {PlatformMode.ESTOP}, 5.0)
    # Latched: every state for the next 90 keeps the e-stop, the page says so, and the button stays latched.
    states = stack.bus.subscriber("platform_state", "queue")
    seen: list[PlatformMode] = []

    def ninety_more() -> bool:
        seen.extend(r.msg.mode for r in states.drain())
        return len(seen) >= 90

    assert wait_until(ninety_more, 15.0), len(seen)
    assert set(seen) == {PlatformMode.ESTOP}, set(seen)
    assert wait_until(lambda: "E-STOP (LATCHED)" in _text(browser) and "mode: ESTOP" in _text(browser), 10.0)
    assert _button(browser, "E-STOP (LATCHED)") is not None


def _req(op: str, **args: Any) -> Any:
    from drivesim.common.messages import ControlRequest

    return ControlRequest(op=op, args=dict(args), origin="test")

"""Headless Chromium for the viewer tests and the benchmark (Debian's chromium and chromium-driver).

An emulated headset: IWER (npm ``iwer``, installed by .ci/run into ``.node/``) injected into every
page before its own scripts, so the page's real WebXR code path runs against it. The product
never loads it: only the tests put it there."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

CHROMEDRIVER = Path("/usr/bin/chromedriver")
REPO = Path(__file__).resolve().parents[2]
IWER_BUNDLE = Path(os.environ.get("DRIVESIM_IWER") or REPO / ".node/node_modules/iwer/build/iwer.min.js")
# The emulated Quest 3, in stereo, installed over the browser's own navigator.xr (headless
# Chromium has one, and IWER 2.5 would otherwise step aside). The device is window.__iwer.
IWER_SETUP = """
window.__iwer = new IWER.XRDevice(IWER.metaQuest3, { stereoEnabled: true });
window.__iwer.installRuntime({ forceInstall: true });
"""
FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
)


def available() -> str:
    """'' when headless Chromium can be driven here, else why not."""
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (pip install -e '.[dev]')"
    if not CHROMEDRIVER.exists() or shutil.which("chromium") is None:
        return "Debian packages chromium and chromium-driver are not installed"
    return ""


def iwer_available() -> str:
    """'' when the WebXR emulator's bundle is here, else why not."""
    if not IWER_BUNDLE.is_file():
        return f"no IWER bundle at {IWER_BUNDLE} (npm install --prefix .node iwer, as .ci/run does)"
    return ""


@contextmanager
def chromium(width: int = 1280, height: int = 800, headset: bool = False) -> Iterator[object]:
    """A fresh headless Chromium (own profile folder, removed afterwards) under Selenium; with
    ``headset``, every page gets IWER's emulated Quest 3 before its scripts run."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="drivesim-chromium-")
    options = webdriver.ChromeOptions()
    for flag in FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={profile}")
    options.add_argument(f"--window-size={width},{height}")
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
    driver.set_page_load_timeout(30)
    if headset:
        source = IWER_BUNDLE.read_text() + IWER_SETUP
        driver.execute_cdp_cmd("Page.addScriptToEvaluateOnNewDocument", {"source": source})
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


def viewer_urls(bus: Any, instance: str = "main") -> dict[str, str]:
    """The viewer's page addresses with its operator token (its ``urls`` control operation;
    status shows them without the token, and the pages refuse controls without it)."""
    from drivesim.common.messages import ControlRequest

    res = bus.query("control", ControlRequest(op="urls", args={}, origin="test"), service="viewer", instance=instance)
    assert res.replies, "the viewer did not answer urls"
    return dict(res.replies[0][1].result)


def same_page(current: str, url: str) -> bool:
    """Is the browser at ``url``'s page? (Opened with ?token=…, the page drops it from the address.)"""
    from urllib.parse import urlsplit

    a, b = urlsplit(current), urlsplit(url)
    return (a.scheme, a.netloc, a.path) == (b.scheme, b.netloc, b.path)

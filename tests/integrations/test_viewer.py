"""The browser viewer at /viewer, in a real headless Chromium against a real
`handprior serve`: the page loads, a dropped BVH completes through REST, the hand
bones move between two screenshots, and a live stream draws hands as they come.

Set HANDPRIOR_UPDATE_SCREENSHOTS=1 to also write docs/img/viewer.png (the README's)."""

from __future__ import annotations

import json
import os
import re
import shutil
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from handprior_runtime.engine.options import DEFAULTS

from ..server.helpers import REPO, start_server, test_model_dir
from .clips import body_clip

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
VIEWER = REPO / "server" / "viewer"
# As the issue asks: no GPU, no network side channels, a fresh profile per run.
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--window-size=1280,720",
                  # WebGL without a GPU: SwiftShader, which Chromium only uses when told to.
                  "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def test_vendored_three_is_the_locked_version():
    lock = json.loads((VIEWER / "package-lock.json").read_text())
    version = lock["packages"]["node_modules/three"]["version"]
    core = (VIEWER / "static" / "vendor" / "three" / "three.core.js").read_text()
    assert re.search(r"const REVISION = '(\d+)'", core).group(1) == version.split(".")[1]
    html = (VIEWER / "static" / "index.html").read_text()
    assert "http://" not in html and "https://" not in html  # nothing fetched from elsewhere
    js = (VIEWER / "static" / "viewer.js").read_text()
    assert not re.search(r"from '(https?:)?//", js)


def test_viewer_is_served(server):
    options = httpx.get(server.http + "/v1/options").json()["options"]
    assert {k: v["default"] for k, v in options.items()} == {k: getattr(DEFAULTS, k) for k in options}
    r = httpx.get(server.http + "/viewer", follow_redirects=True)
    assert r.status_code == 200 and "handprior viewer" in r.text
    js = httpx.get(server.http + "/viewer/vendor/three/BVHLoader.js")
    assert js.status_code == 200 and "class BVHLoader" in js.text


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> str:
    return test_model_dir(tmp_path_factory)


@pytest.fixture(scope="module")
def server(tmp_path_factory, model):
    live = start_server(tmp_path_factory.mktemp("viewer-server"), model)
    yield live
    live.stop()


@pytest.fixture()
def browser(tmp_path):
    if CHROMIUM is None or CHROMEDRIVER is None:
        pytest.skip("needs Chromium and chromedriver (Debian: apt-get install chromium chromium-driver)")
    webdriver = pytest.importorskip("selenium.webdriver", reason="needs selenium (the test extra)")
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in CHROMIUM_FLAGS + [f"--user-data-dir={tmp_path / 'profile'}"]:
        opts.add_argument(flag)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    driver.set_script_timeout(30)
    yield driver
    driver.quit()


def _wait(driver, js: str, until, timeout: float = 240.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = driver.execute_script(f"return {js}")
        if until(value):
            return value
        time.sleep(0.2)
    raise AssertionError(f"{js} never got there; last {value!r}; page error {driver.execute_script('return window.viewer.lastError')}")


def _clip(tmp: Path) -> Path:
    return body_clip(tmp, frames=90, degrees=25)


def _open(driver, path: Path) -> str:
    """Choose a file as a person would and wait for its completion."""
    driver.execute_script("window.viewer.state = 'choosing'")
    driver.find_element("id", "file").send_keys(str(path))
    return _wait(driver, "window.viewer.state", lambda s: s in ("ready", "error"))


def _hands_at(driver, frame: int) -> np.ndarray:
    driver.execute_script(f"window.viewer.setFrame({frame})")
    return np.array(driver.execute_script("return window.viewer.handPositions()"))


@pytest.mark.timeout(900)  # three completions and a real-time stream on a shared 2-core machine
def test_drop_complete_scrub_and_stream_live(tmp_path, server, browser):
    clip = _clip(tmp_path)
    browser.get(server.http + "/viewer/")
    assert _wait(browser, "window.viewer && window.viewer.state", lambda s: s == "empty") == "empty"
    # The form shows the server's defaults (GET /v1/options, from engine/options.py).
    _wait(browser, "window.viewer.options", lambda o: o is not None)
    form = browser.execute_script("return ['steps', 'guidance', 'seed', 'commit'].map((id) => Number(document.getElementById(id).value))")
    assert form == [DEFAULTS.steps, DEFAULTS.guidance, DEFAULTS.seed, DEFAULTS.commit]
    # A body-only clip: completed through REST and shown alone.
    assert _open(browser, clip) == "ready"
    figures = browser.execute_script("return window.viewer.figures")
    assert [f["kind"] for f in figures] == ["generated"] and figures[0]["hand"] >= 30
    browser.execute_script("window.viewer.pause()")
    a = _hands_at(browser, 10)
    shot_a = browser.get_screenshot_as_png()
    b = _hands_at(browser, 70)
    shot_b = browser.get_screenshot_as_png()
    assert np.isfinite(a).all() and np.abs(a - b).max() > 1e-3  # the hands move ...
    assert shot_a != shot_b  # ... and the picture with them

    # A clip with hands (the completion itself, fingers and all): captured and generated side by side.
    completed = tmp_path / "with_hands.bvh"
    completed.write_text(httpx.post(server.http + "/v1/complete", params={"steps": 4, "seed": 1},
                                    content=clip.read_text(), timeout=120).text)
    assert _open(browser, completed) == "ready"
    assert [f["kind"] for f in browser.execute_script("return window.viewer.figures")] == ["captured", "generated"]
    browser.execute_script("window.viewer.pause()")
    _hands_at(browser, 60)
    time.sleep(0.3)
    shot = tmp_path / "viewer.png"
    browser.get_screenshot_as_file(str(shot))
    if os.environ.get("HANDPRIOR_UPDATE_SCREENSHOTS") == "1":
        (REPO / "docs" / "img").mkdir(parents=True, exist_ok=True)
        shutil.copy(shot, REPO / "docs" / "img" / "viewer.png")

    # Live: the body goes out frame by frame over /v1/stream, hands come back.
    assert _open(browser, clip) == "ready"
    browser.find_element("id", "live").click()
    during = _wait(browser, "window.viewer.live", lambda v: v is not None and v["received"] > 0, timeout=240)
    assert during["sent"] >= during["received"]  # the body never waits for its hands
    _wait(browser, "window.viewer.state", lambda s: s in ("live-done", "error"), timeout=240)
    done = browser.execute_script("return window.viewer.lastLive")
    frames = browser.execute_script("return window.viewer.frames")
    assert done == {"sent": frames, "received": frames}  # one hand frame back per body frame
    a, b = _hands_at(browser, 30), _hands_at(browser, 90)
    assert np.isfinite(a).all() and np.abs(a - b).max() > 1e-3
    assert browser.execute_script("return window.viewer.lastError") is None


def test_a_refused_file_is_shown_not_thrown(tmp_path, server, browser):
    bad = tmp_path / "arms.bvh"
    bad.write_text("HIERARCHY\nROOT A\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"
                   " End Site\n {\n  OFFSET 0 1 0\n }\n}\nMOTION\nFrames: 2\nFrame Time: 0.0333333\n0 0 0 0 0 0\n0 0 0 0 0 0\n")
    browser.get(server.http + "/viewer/")
    _wait(browser, "window.viewer && window.viewer.state", lambda s: s == "empty")
    assert _open(browser, bad) == "error"
    message = browser.find_element("id", "status").text
    assert "bad_rig" in message, message

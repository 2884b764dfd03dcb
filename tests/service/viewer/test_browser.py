"""The viewer and /docs in a real headless Chromium against a real ``suction-grasp serve``.

Needs Debian's ``chromium`` and ``chromium-driver`` (``make install-dev`` installs them
as root) and Selenium; skipped, saying why, only when no Chromium can be had. Nothing
is fetched from the internet: the page and the docs load every asset from the service.

``VIEWER_SCREENSHOTS=DIR`` also writes the two screenshots the docs show (the bundled
clutter example and, when ``../shared/data`` is there, a real frame) into DIR.
"""

from __future__ import annotations

import io
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image

REPO_ROOT = Path(__file__).resolve().parents[3]
REAL_FRAME_DIR = REPO_ROOT.parent / "shared" / "data" / "depth" / "arc_robot_vision" / \
    "suction_demo"
START_TIMEOUT_S = 90.0
WAIT_S = 60.0
API_KEY = "viewer-test-key-0123456789"
CHROMIUM = next((p for p in (shutil.which("chromium"), shutil.which("chromium-browser"),
                             "/usr/bin/chromium") if p and Path(p).is_file()), None)
CHROMEDRIVER = next((p for p in (shutil.which("chromedriver"), "/usr/bin/chromedriver")
                     if p and Path(p).is_file()), None)

webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed")
if CHROMIUM is None or CHROMEDRIVER is None:
    pytest.skip("no chromium + chromium-driver on this machine (make install-dev installs "
                "them as root: apt-get install chromium chromium-driver)",
                allow_module_level=True)

from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.common.keys import Keys  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def server(tmp_path_factory) -> Iterator[str]:
    """A real ``serve`` (bundled model, API keys on) on a free loopback port."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    data_dir = tmp_path_factory.mktemp("data")
    env = {**os.environ, "SUCTION_GRASP_AUTH_ENABLED": "true",
           "SUCTION_GRASP_API_KEYS": API_KEY, "SUCTION_GRASP_DATA_DIR": str(data_dir),
           "SUCTION_GRASP_LOG_LEVEL": "WARNING", "SUCTION_GRASP_REQUEST_TIMEOUT_S": "60"}
    process = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1",
         "--port", str(port)],
        cwd=REPO_ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=1.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline or process.poll() is not None:
                raise AssertionError("serve did not come up")
            time.sleep(0.2)
        yield url
    finally:
        process.send_signal(signal.SIGTERM)
        process.wait(timeout=30)


def _driver(width: int, height: int):
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                f"--window-size={width},{height}", "--no-first-run",
                "--disable-background-networking"):
        options.add_argument(arg)
    return webdriver.Chrome(service=webdriver.ChromeService(executable_path=CHROMEDRIVER),
                            options=options)


@pytest.fixture
def browser() -> Iterator[object]:
    driver = _driver(1280, 800)
    try:
        yield driver
    finally:
        driver.quit()


def _wait(driver, condition, timeout: float = WAIT_S):
    return WebDriverWait(driver, timeout).until(lambda d: condition(d))


def _open_viewer(driver, url: str) -> None:
    driver.get(f"{url}/viewer")
    key = driver.find_element(By.ID, "api-key")
    key.send_keys(API_KEY)
    _wait(driver, lambda d: len(d.find_elements(By.CSS_SELECTOR, "#example option")) > 1)


def _wait_for_grasps(driver) -> list[dict]:
    _wait(driver, lambda d: d.execute_script(
        "return window.viewerState.predict && window.viewerState.heat.length > 0"))
    return driver.execute_script("return window.viewerState.predict.grasps")


def _canvas_png(driver, element_id: str) -> np.ndarray:
    png = driver.find_element(By.ID, element_id).screenshot_as_png
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def _save_page(driver, path: Path) -> None:
    """A screenshot of the page from its top, tall enough to show both views."""
    driver.set_window_size(1280, 1180)
    driver.execute_script("window.scrollTo(0, 0); document.activeElement.blur();")
    time.sleep(0.5)
    driver.save_screenshot(str(path))


def _example_score(url: str, pixel: list[int]) -> dict:
    """/v1/score of ``pixel`` on the bundled example, straight from the API."""
    from service.viewer import static_dir

    examples = static_dir() / "examples"
    import json

    meta = json.loads((examples / "clutter.json").read_text())
    request = {"intrinsics": meta["intrinsics"], "camera_to_base": meta["camera_to_base"],
               "points": [{"pixel": pixel}]}
    response = httpx.post(
        f"{url}/v1/score", headers={"X-API-Key": API_KEY}, timeout=WAIT_S,
        files={"depth": ("clutter.png", (examples / "clutter.png").read_bytes(), "image/png")},
        data={"request": json.dumps(request), "scale": str(meta["scale"])})
    assert response.status_code == 200, response.text
    return response.json()["scores"][0]


def test_viewer_shows_grasps_and_scores_a_clicked_point(server, browser) -> None:
    _open_viewer(browser, server)
    browser.find_element(By.ID, "load-example").click()
    grasps = _wait_for_grasps(browser)
    assert grasps, browser.find_element(By.ID, "status").text
    # One marker per grasp in the list, ranks in order.
    items = browser.find_elements(By.CSS_SELECTOR, "#grasp-list li.grasp")
    assert [int(li.get_attribute("data-rank")) for li in items] == list(range(len(grasps)))
    # The depth canvas is drawn: many distinct colours, not one fill.
    pixels = _canvas_png(browser, "depth-canvas")
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 50
    assert len(np.unique(_canvas_png(browser, "cloud-canvas").reshape(-1, 3), axis=0)) > 5
    timings = browser.find_elements(By.CSS_SELECTOR, "#timings td")
    assert any(td.text == "total" for td in timings)
    # Click the top grasp's pixel on the canvas.
    canvas = browser.find_element(By.ID, "depth-canvas")
    u, v = (int(round(c)) for c in grasps[0]["pixel"])
    size = browser.execute_script(
        "const r = arguments[0].getBoundingClientRect(); const s = window.viewerState;"
        "return [s.imageSize[0], s.imageSize[1], r.width, r.height];", canvas)
    x = (u + 0.5) * size[2] / size[0] - size[2] / 2
    y = (v + 0.5) * size[3] / size[1] - size[3] / 2
    webdriver.ActionChains(browser).move_to_element_with_offset(canvas, x, y).click().perform()
    _wait(browser, lambda d: d.execute_script("return window.viewerState.scored !== null"))
    clicked = browser.execute_script("return window.viewerState.cursor")
    assert abs(clicked[0] - u) <= 1 and abs(clicked[1] - v) <= 1  # CSS px are whole
    expected = _example_score(server, clicked)
    panel = {dd.get_attribute("data-field"): dd.text
             for dd in browser.find_elements(By.CSS_SELECTOR, "#score-panel dd")}
    assert expected["valid"] and panel["valid"] == "yes"
    for field in ("seal", "wrench", "quality"):
        assert panel[field] == f"{expected[field]:.3f}", (field, panel, expected)
    assert panel["score"] == ("–" if expected["score"] is None else f"{expected['score']:.3f}")
    assert panel["collision"] == ("yes" if expected["collision"] else "no")
    shots = os.environ.get("VIEWER_SCREENSHOTS")
    if shots:
        _save_page(browser, Path(shots) / "viewer-clutter.png")


def test_viewer_is_keyboard_operable(server, browser) -> None:
    _open_viewer(browser, server)
    browser.find_element(By.ID, "load-example").send_keys(Keys.ENTER)
    _wait_for_grasps(browser)
    canvas = browser.find_element(By.ID, "depth-canvas")
    canvas.send_keys(Keys.ARROW_RIGHT, Keys.ARROW_DOWN, Keys.ENTER)
    _wait(browser, lambda d: d.execute_script("return window.viewerState.scored !== null"))
    assert browser.find_element(By.CSS_SELECTOR, '#score-panel [data-field="seal"]').text != "–"


def test_viewer_layout_fits_a_narrow_screen(server) -> None:
    driver = _driver(420, 900)
    try:
        _open_viewer(driver, server)
        # Headless Chromium's narrowest window is about 500 px wide.
        inner, scroll = driver.execute_script(
            "return [window.innerWidth, document.documentElement.scrollWidth]")
        assert inner <= 520 and scroll <= inner  # no horizontal scrolling
    finally:
        driver.quit()


def test_viewer_renders_an_uploaded_real_frame(server, browser, tmp_path) -> None:
    if not REAL_FRAME_DIR.is_dir():
        pytest.skip("../shared/data is not here")
    _open_viewer(browser, server)
    browser.find_element(By.ID, "depth-file").send_keys(
        str(REAL_FRAME_DIR / "test-image.depth.png"))
    scale = browser.find_element(By.ID, "scale")
    scale.clear()
    scale.send_keys("0.0001")  # deci-millimetres
    browser.find_element(By.ID, "intrinsics-file").send_keys(
        str(REAL_FRAME_DIR / "test-camera-intrinsics.txt"))
    _wait(browser, lambda d: d.find_element(By.ID, "fx").get_attribute("value") != "")
    assert browser.find_element(By.ID, "width").get_attribute("value") == "640"
    browser.find_element(By.ID, "run").click()
    grasps = _wait_for_grasps(browser)
    assert grasps
    shots = os.environ.get("VIEWER_SCREENSHOTS")
    if shots:
        _save_page(browser, Path(shots) / "viewer-real-frame.png")


def test_docs_render_without_internet(server, browser) -> None:
    browser.get(f"{server}/docs")
    _wait(browser, lambda d: len(d.find_elements(By.CSS_SELECTOR, ".opblock")) > 3)
    text = browser.find_element(By.CSS_SELECTOR, ".swagger-ui").text
    assert "/v1/score" in text and "/v1/predict" in text
    browser.get(f"{server}/redoc")
    _wait(browser, lambda d: "/v1/score" in d.find_element(By.TAG_NAME, "body").text)

"""The viewer in headless Chromium (Debian's chromium, driven by Playwright):
drag to turn the volume and see the canvas change; edit the transfer function
and see it change again; the overlay shows numbers.  A screenshot is saved as
a test artifact (test-artifacts/viewer.png)."""

from __future__ import annotations

import asyncio
import os
import shutil
import threading
import time

import pytest

import diaphane

pytest.importorskip("aiohttp", reason="pip install aiohttp to run the server")
sync_api = pytest.importorskip("playwright.sync_api", reason="pip install playwright (the Python package)")

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
if CHROMIUM is None:
    pytest.skip("no chromium on PATH (apt-get install chromium)", allow_module_level=True)

from diaphane.view.server import Server
from diaphane.view.state import domain_info as volume_info, initial_state  # noqa: E402
from diaphane.drivers import open_driver  # noqa: E402
from diaphane.transport import SelfComm  # noqa: E402

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic"]
ARTIFACTS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "test-artifacts")


@pytest.fixture
def server():
    vol = diaphane.datasets.ct_phantom(64)
    lo, hi = vol.value_range
    state = initial_state(vol, (384, 384))
    srv = Server(open_driver(SelfComm(), vol), state, volume_info(vol, vol.native().histogram(lo, hi, 64)), port=0,
                 token="t0ken")
    ready = threading.Event()
    t = threading.Thread(target=lambda: asyncio.run(srv.run(ready, announce=lambda m: None)), daemon=True)
    t.start()
    assert ready.wait(10)
    yield srv
    srv.stop.set()
    t.join(5)


def canvas_digest(page):
    return page.evaluate("""() => { const c = document.getElementById('view');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let h = 0;
        for (let i = 0; i < d.length; i += 7) h = (h * 31 + d[i]) >>> 0; return h; }""")


def frames(page):
    return int(page.evaluate("+document.getElementById('view').dataset.frames || 0"))


def wait_for_new_frames(page, since, n=1, timeout=15):
    t0 = time.monotonic()
    while frames(page) < since + n:
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"no new frame in {timeout} s")
        page.wait_for_timeout(50)
    page.wait_for_timeout(400)  # let the still frame arrive


def test_turn_edit_and_read_the_overlay(server):
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        page = browser.new_page(viewport={"width": 1100, "height": 720})
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(server.url())
        page.wait_for_function("(+document.getElementById('view').dataset.frames || 0) >= 1", timeout=20000)
        page.wait_for_timeout(500)
        first = canvas_digest(page)
        n = frames(page)
        box = page.locator("#view").bounding_box()
        x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        page.mouse.move(x, y)
        page.mouse.down()
        for i in range(12):
            page.mouse.move(x + 12 * i, y + 4 * i)
            page.wait_for_timeout(16)
        page.mouse.up()
        wait_for_new_frames(page, n)
        turned = canvas_digest(page)
        assert turned != first, "dragging must turn the view"
        # transfer function: lift the last opacity point to full opacity
        tf = page.locator("#tf").bounding_box()
        n = frames(page)
        page.mouse.move(tf["x"] + tf["width"] - 1, tf["y"] + tf["height"] * 0.8)
        page.mouse.down()
        page.mouse.move(tf["x"] + tf["width"] - 1, tf["y"] + 4, steps=5)
        page.mouse.up()
        wait_for_new_frames(page, n)
        edited = canvas_digest(page)
        assert edited != turned, "editing the transfer function must change the image"
        overlay = page.locator("#overlay").inner_text()
        for key in ("fps", "latency", "render", "frame"):
            assert key in overlay
        assert any(ch.isdigit() for ch in overlay.split("latency")[1][:8]), overlay
        os.makedirs(ARTIFACTS, exist_ok=True)
        page.screenshot(path=os.path.join(ARTIFACTS, "viewer.png"))
        assert not errors, errors
        browser.close()

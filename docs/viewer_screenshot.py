"""The screenshot of docs/viewer.md: the viewer on the InVesalius head CT
(shared/DATA.md; ``apt-get install invesalius-examples``) in headless Chromium,
with a clip plane through the skull, shading and a bone-like transfer function.

    .venv/bin/python docs/viewer_screenshot.py [-o docs/viewer.png] [--viewport 1280x800]

The image is written as the browser shows it (panel included).
"""

from __future__ import annotations

import argparse
import asyncio
import shutil
import threading
import time

CRANIUM = "/usr/share/doc/invesalius-examples/examples/Cranium.inv3"


def skull_scene(domain, size):
    """Bone opaque, soft tissue and air transparent; the right half cut away."""
    import diaphane
    tf = diaphane.TransferFunction([(-1024, 0.55, 0.25, 0.15), (200, 0.85, 0.6, 0.45), (700, 0.95, 0.9, 0.8),
                                    (2986, 1.0, 1.0, 1.0)],
                                   [(-1024, 0.0), (180, 0.0), (350, 0.25), (1200, 0.7), (2986, 0.9)],
                                   (-1024, 2986), name="skull")
    cam = diaphane.Camera.fit(domain, azimuth=215, elevation=15, aspect=size[0] / size[1]).zoom(1.25)
    return diaphane.Scene(cam, tf, size[0], size[1], shading=True, clip_planes=[(domain.center, (1.0, 0.0, 0.0))],
                          background=(0.05, 0.06, 0.08))


def screenshot(out: str, path: str = CRANIUM, viewport=(1280, 800), timeout: float = 300.0) -> str:
    from playwright.sync_api import sync_playwright

    from diaphane.drivers import open_driver
    from diaphane.io import open_source
    from diaphane.transport import SelfComm
    from diaphane.view.server import Server
    from diaphane.view.state import domain_info, initial_state
    source = open_source(path)
    driver = open_driver(SelfComm(), source)
    view = (viewport[0] - 330, viewport[1])  # the page's side panel is 330 CSS pixels wide
    state = initial_state(driver.domain, view, skull_scene(driver.domain, view))
    server = Server(driver, state, domain_info(driver.domain, driver.histogram(64), source), port=0, token="shot")
    ready = threading.Event()
    thread = threading.Thread(target=lambda: asyncio.run(server.run(ready, announce=lambda m: None)), daemon=True)
    thread.start()
    ready.wait(10)
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium, args=["--headless", "--no-sandbox", "--disable-gpu",
                                                                        "--disable-quic"])
            page = browser.new_page(viewport={"width": viewport[0], "height": viewport[1]})
            page.goto(server.url())
            t0 = time.monotonic()
            while time.monotonic() - t0 < timeout:  # the still frame at the view's size
                frames = page.evaluate("window.diaphane ? window.diaphane.frames : []")
                if any(f["level"] == 1 and (f["w"], f["h"]) == view for f in frames):
                    break
                page.wait_for_timeout(200)
            else:
                raise RuntimeError(f"no {view[0]}x{view[1]} frame within {timeout:g} s")
            page.wait_for_timeout(500)
            page.screenshot(path=out)
            browser.close()
    finally:
        server.stop.set()
        thread.join(10)
        driver.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--out", default="docs/viewer.png")
    ap.add_argument("--viewport", default="1280x800")
    ap.add_argument("--input", default=CRANIUM)
    args = ap.parse_args()
    w, h = (int(v) for v in args.viewport.lower().split("x"))
    print(screenshot(args.out, args.input, (w, h)))


if __name__ == "__main__":
    main()

"""The viewer in headless Chromium (Playwright, as tests/test_browser.py):
frames at the window's size and aspect, following resizes; a clip plane that
cuts away its half of a two-material volume; the preset menu; anatomical
orientation labels for a NIfTI volume; the time slider and the keyboard;
scene files saved and loaded; a PNG saved at a chosen size."""

from __future__ import annotations

import asyncio
import json
import os
import sys
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

import diaphane

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from test_browser import ARTIFACTS, CHROMIUM, FLAGS, sync_api  # noqa: E402  (its skips apply here too)

from diaphane.drivers import open_driver  # noqa: E402
from diaphane.io.series import ArraySeries  # noqa: E402
from diaphane.transport import SelfComm  # noqa: E402
from diaphane.view.server import Server  # noqa: E402
from diaphane.view.state import domain_info, initial_state  # noqa: E402


class Served:
    """A server for ``source`` in a thread, and a Chromium page on it."""

    def __init__(self, source, viewport=(1280, 800), size=(256, 256), dpr=1, max_size=2048):
        driver = open_driver(SelfComm(), source)
        dom = driver.domain
        hist = driver.histogram(64)
        state = replace(initial_state(dom, size), max_size=max_size)
        self.server = Server(driver, state, domain_info(dom, hist, source), port=0, token="tk")
        ready = threading.Event()
        self.thread = threading.Thread(target=lambda: asyncio.run(self.server.run(ready, announce=lambda m: None)),
                                       daemon=True)
        self.thread.start()
        assert ready.wait(10)
        self.pw = sync_api.sync_playwright().start()
        self.browser = self.pw.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        self.page = self.browser.new_page(viewport={"width": viewport[0], "height": viewport[1]}, accept_downloads=True,
                                          device_scale_factor=dpr)
        self.errors: list[str] = []
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.goto(self.server.url())
        self.page.wait_for_function("window.diaphane && window.diaphane.frames.length >= 1", timeout=30000)

    def close(self):
        assert not self.errors, self.errors
        self.browser.close()
        self.pw.stop()
        self.server.stop.set()
        self.thread.join(10)

    # -- what the page shows -------------------------------------------------------------
    def frames(self) -> list[dict]:
        return self.page.evaluate("window.diaphane.frames")

    def count(self) -> int:
        """Frames drawn so far."""
        return int(self.page.evaluate("+document.getElementById('view').dataset.frames || 0"))

    def wait_frame(self, pred, since: int | None = None, timeout: float = 60.0) -> dict:
        """The first still frame after the ``since``-th one (default: now) that satisfies ``pred``."""
        n0 = self.count() if since is None else since
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            for f in self.frames():
                if f["n"] > n0 and f["level"] == 1 and pred(f):
                    self.page.wait_for_timeout(100)  # drawn
                    return f
            self.page.wait_for_timeout(50)
        raise AssertionError(f"no still frame as expected within {timeout} s; last: {self.frames()[-3:]}")

    def click(self, selector: str, pred=lambda f: True, settle: int = 300) -> dict:
        """Click ``selector`` and wait for the still frame that follows (drawn)."""
        n = self.count()
        self.page.click(selector)
        f = self.wait_frame(pred, since=n)
        self.page.wait_for_timeout(settle)
        return f

    def upload(self, button: str, path) -> dict:
        """Pick ``path`` in the file chooser ``button`` opens; the still frame after it."""
        n = self.count()
        with self.page.expect_file_chooser() as fc:
            self.page.click(button)
        fc.value.set_files(str(path))
        return self.wait_frame(lambda f: True, since=n)

    def stage(self) -> tuple[float, float]:
        b = self.page.locator("#stage").bounding_box()
        return b["width"], b["height"]

    def pixels(self) -> np.ndarray:
        data = self.page.evaluate("""() => { const c = document.getElementById('view');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height);
            return [c.width, c.height, Array.from(d.data)]; }""")
        w, h, flat = data
        return np.array(flat, np.uint8).reshape(h, w, 4)[..., :3]


@pytest.fixture
def phantom():
    s = Served(diaphane.datasets.ct_phantom(40))
    yield s
    s.close()


def test_frames_follow_the_window_size_and_aspect(phantom):
    s = phantom
    w, h = s.stage()
    assert (w, h) == (1280 - 330, 800)
    f = s.wait_frame(lambda f: f["w"] > 512 and f["h"] > 512, since=0)
    assert f["w"] * f["h"] > 512 * 512 and (f["w"], f["h"]) == (round(w), round(h))
    assert abs(f["w"] / f["h"] - w / h) < 0.01
    n = s.count()
    s.page.set_viewport_size({"width": 800, "height": 600})
    w2, h2 = s.stage()
    f2 = s.wait_frame(lambda f: (f["w"], f["h"]) == (round(w2), round(h2)), since=n)
    assert abs(f2["w"] / f2["h"] - w2 / h2) < 0.01 and f2["w"] < f["w"]
    # the canvas shows the frame at its own aspect
    assert s.page.evaluate("[document.getElementById('view').width, document.getElementById('view').height]") == \
        [f2["w"], f2["h"]]


def two_materials(n=40):
    """A slab centred on the origin: value 1 where x < 0, value 2 where x >= 0, air around it."""
    arr = np.zeros((n, n, n), np.float32)
    q = n // 5
    arr[q:n - q, q:n - q, q:n // 2] = 1.0
    arr[q:n - q, q:n - q, n // 2:n - q] = 2.0
    s = 2.0 / (n - 1)
    return diaphane.Volume(arr, (s, s, s), (-1.0, -1.0, -1.0))


def material_sides(px: np.ndarray, background=(13, 15, 20)) -> tuple[float, float]:
    """The share of volume (non-background) pixels left and right of the image's
    centre (a band of a tenth of the width around it left out)."""
    d = np.abs(px.astype(int) - np.array(background)).max(axis=-1) > 12
    w = px.shape[1]
    return float(d[:, : int(0.45 * w)].mean()), float(d[:, int(0.55 * w):].mean())


def test_a_clip_plane_cuts_away_its_half():
    s = Served(two_materials(), viewport=(1000, 700))
    try:
        page = s.page
        s.click("#views button[data-view='−y']", lambda f: f["seq"] >= 1, settle=500)  # +x to the right of the screen
        before = s.pixels()
        left, right = material_sides(before)
        assert left > 0.1 and right > 0.1, (left, right)
        s.click("#clip-add")  # a plane through the centre, facing the view
        added = s.pixels()
        assert np.abs(added.astype(int) - before.astype(int)).max() > 30, "adding a plane changes the image"
        assert page.locator("#clip-list .plane").count() == 1
        s.click("#clip-list .plane button[data-n='x']")  # keep x >= 0: the left material goes
        left, right = material_sides(s.pixels())
        assert left < 0.005 and right > 0.1, (left, right)
        planes = s.server.state.scene.clip_planes
        assert len(planes) == 1 and np.allclose(planes[0][1], (1, 0, 0)) and np.allclose(planes[0][0], 0, atol=1e-9)
        s.click("#clip-list .plane .flip")  # now the right one goes
        left, right = material_sides(s.pixels())
        assert left > 0.1 and right < 0.005, (left, right)
        s.click("#clip-list .plane .remove")
        assert s.server.state.scene.clip_planes == ()
        left, right = material_sides(s.pixels())
        assert left > 0.1 and right > 0.1
    finally:
        s.close()


def test_the_preset_menu_changes_the_image(phantom):
    s = phantom
    s.wait_frame(lambda f: f["w"] > 512, since=0)
    page = s.page
    page.wait_for_timeout(300)
    before = s.pixels()
    options = page.eval_on_selector_all("#preset option", "os => os.map(o => o.value)")
    assert {"ramp", "bands", "high"} <= set(options)
    n = s.count()
    page.select_option("#preset", "bands")
    s.wait_frame(lambda f: True, since=n)
    page.wait_for_timeout(300)
    after = s.pixels()
    assert np.abs(after.astype(int) - before.astype(int)).max() > 30
    tf = s.server.state.scene.transfer_function
    assert len(tf.opacities) == 11 and tf.name == "viridis"
    # the editor shows the preset's curve (the server told every viewer)
    assert page.evaluate("document.getElementById('colormap').value") == "viridis"


def test_the_jitter_and_preintegration_boxes_reach_the_server(phantom):
    s = phantom
    s.wait_frame(lambda f: f["w"] > 512, since=0)
    s.click("#jitter")
    assert s.server.state.scene.jitter
    s.click("#preintegrated")
    assert s.server.state.scene.preintegrated
    # a projection turns pre-integration off, and the panel shows it
    n = s.count()
    s.page.select_option("#method", "mip")
    s.wait_frame(lambda f: True, since=n)
    s.page.wait_for_timeout(300)
    assert s.server.state.scene.method == "mip" and not s.server.state.scene.preintegrated
    assert s.page.evaluate("document.getElementById('preintegrated').checked") is False
    assert s.page.evaluate("document.getElementById('jitter').checked") is True


def test_orientation_labels_for_a_nifti_volume(tmp_path):
    nib = pytest.importorskip("nibabel", reason="pip install nibabel to write a NIfTI file")
    arr = diaphane.datasets.ct_phantom(32).array.transpose(2, 1, 0)  # nibabel's (x, y, z)
    path = tmp_path / "head.nii"
    affine = np.diag([-1.5, 1.5, 2.0, 1.0])                       # index x runs toward the patient's left
    affine[0, 3] = 31 * 1.5
    nib.save(nib.Nifti1Image(np.ascontiguousarray(arr), affine), str(path))
    s = Served(diaphane.io.open_source(str(path)), viewport=(900, 600))
    try:
        labels = s.page.eval_on_selector_all("#axes text", "ts => ts.map(t => t.textContent)")
        assert sorted(labels) == sorted("RLAPSI"), labels
        buttons = s.page.eval_on_selector_all("#views button", "bs => bs.map(b => b.textContent)")
        assert buttons == list("RLAPSI")
        assert s.page.locator("#scalebar .label").inner_text().endswith(" mm")
        assert s.page.locator("#volume-name").inner_text().endswith(" · LAS (x flipped)")  # the index axes
        n = s.count()
        s.page.click("#views button[data-view='A']")       # from the front: looking toward posterior
        s.wait_frame(lambda f: f["seq"] >= 1, since=n)
        cam = s.server.state.camera
        d = np.subtract(cam.focal_point, cam.position)
        assert d[1] < 0 and abs(d[0]) < 1e-9 and abs(d[2]) < 1e-9
    finally:
        s.close()
    plain = Served(diaphane.datasets.ct_phantom(24), viewport=(900, 600))
    try:
        labels = plain.page.eval_on_selector_all("#axes text", "ts => ts.map(t => t.textContent)")
        assert sorted(labels) == sorted(["x", "−x", "y", "−y", "z", "−z"])
    finally:
        plain.close()


def test_the_time_slider_and_play_change_the_step():
    arr = diaphane.datasets.time_varying_array(24, 6)
    s = Served(ArraySeries(arr), viewport=(900, 600))
    try:
        page = s.page
        assert page.locator("#time-section").is_visible()
        n = s.count()
        page.evaluate("""() => { const t = document.getElementById('time'); t.value = 4;
                                 t.dispatchEvent(new Event('input')); }""")
        f = s.wait_frame(lambda f: f["step"] == 4, since=n)
        assert f["step"] == 4 and "4 / 5" in page.locator("#overlay").inner_text()
        assert s.server.state.scene.time_step == 4
        page.fill("#fps", "20")
        page.locator("#fps").dispatch_event("change")
        n = s.count()
        page.locator("#stage").focus()
        page.keyboard.press(" ")                             # space plays
        steps = set()
        t0 = time.monotonic()
        while len(steps) < 3 and time.monotonic() - t0 < 60:
            steps |= {f["step"] for f in s.frames()[-10:]} - {4}
            page.wait_for_timeout(100)
        assert len(steps) >= 3, steps
        assert s.server.state.playing and s.server.state.loop and s.server.state.fps == 20
        page.keyboard.press(" ")                             # and pauses
        page.wait_for_timeout(300)
        assert not s.server.state.playing
    finally:
        s.close()


def test_keys_turn_zoom_reset_and_save_a_png(phantom):
    s = phantom
    page = s.page
    s.wait_frame(lambda f: f["w"] > 512, since=0)
    page.locator("#stage").focus()
    cam0 = s.server.state.camera
    page.keyboard.press("ArrowLeft")
    page.wait_for_timeout(300)
    cam1 = s.server.state.camera
    assert cam1.position != cam0.position and cam1.focal_point == cam0.focal_point
    page.keyboard.press("+")
    page.wait_for_timeout(300)
    cam2 = s.server.state.camera
    assert np.linalg.norm(np.subtract(cam2.position, cam2.focal_point)) < \
        np.linalg.norm(np.subtract(cam1.position, cam1.focal_point))
    page.keyboard.press("r")
    page.wait_for_timeout(300)
    assert s.server.state.camera == cam0
    page.select_option("#png-size", "2")
    view = [round(v) for v in s.stage()]  # the still frame's size
    with page.expect_download(timeout=120000) as dl:
        page.keyboard.press("s")
    assert dl.value.suggested_filename == f"diaphane-{2 * view[0]}x{2 * view[1]}.png"
    png = open(dl.value.path(), "rb").read()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert int.from_bytes(png[16:20], "big") == 2 * view[0] and int.from_bytes(png[20:24], "big") == 2 * view[1]


def test_scene_and_transfer_function_files_round_trip(phantom, tmp_path):
    s = phantom
    page = s.page
    s.wait_frame(lambda f: f["w"] > 512, since=0)
    with page.expect_download() as dl:
        page.click("#scene-save")
    scene = diaphane.Scene.from_dict(json.load(open(dl.value.path())))
    assert scene == s.server.state.scene
    # a scene the CLI would render, loaded in the page: the server shows it at the view's size
    other = scene.replace(camera=scene.camera.orbit(90, 0), method="mip", clip_planes=[((0, 0, 0), (0, 0, 1))])
    other.save(tmp_path / "other.json")
    s.upload("#scene-load", tmp_path / "other.json")
    assert s.server.state.scene == other.replace(width=scene.width, height=scene.height)
    assert page.evaluate("document.getElementById('method').value") == "mip"
    assert page.locator("#clip-list .plane").count() == 1
    # a transfer-function file
    tf = diaphane.TransferFunction([(-1000, 1, 0, 0), (1000, 0, 0, 1)], [(-1000, 0), (1000, 0.3)], name="red-blue")
    (tmp_path / "tf.json").write_text(json.dumps(tf.to_dict()))
    s.upload("#tf-load", tmp_path / "tf.json")
    assert s.server.state.scene.transfer_function == tf
    with page.expect_download() as dl:
        page.click("#tf-save")
    assert diaphane.TransferFunction.load(dl.value.path()) == tf   # what `--preset FILE.json` reads
    # a preset file: the server builds it for the data (a percentile preset needs its histogram)
    from diaphane.model.presets import Preset
    preset = Preset("warm-mip", "", "percentile", [(0, 1, 0.5, 0), (100, 1, 1, 1)], [(0, 0), (100, 1)], method="mip")
    preset.save(tmp_path / "preset.json")
    s.upload("#tf-load", tmp_path / "preset.json")
    assert s.server.state.scene.transfer_function == preset.build(s.server.driver.domain)
    assert s.server.state.scene.method == "mip"
    os.makedirs(ARTIFACTS, exist_ok=True)
    page.screenshot(path=os.path.join(ARTIFACTS, "viewer-controls.png"))


@pytest.mark.slow
def test_the_docs_screenshot_on_the_head_ct(tmp_path):
    """docs/viewer_screenshot.py on the real volume of shared/DATA.md."""
    import importlib.util
    spec = importlib.util.spec_from_file_location(
        "viewer_screenshot", os.path.join(os.path.dirname(ARTIFACTS), "docs", "viewer_screenshot.py"))
    shot = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(shot)
    if not os.path.exists(shot.CRANIUM):
        pytest.skip("apt-get install invesalius-examples for the head CT")
    out = shot.screenshot(str(tmp_path / "viewer.png"), viewport=(900, 600))
    png = open(out, "rb").read()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and int.from_bytes(png[16:20], "big") == 900
    assert len(png) > 50_000  # a picture, not an empty page


def test_frames_take_the_device_pixel_ratio_up_to_the_server_maximum():
    s = Served(diaphane.datasets.ct_phantom(32), viewport=(1280, 800), dpr=2, max_size=1200)
    try:
        w, h = s.stage()                                    # 950 x 800 CSS pixels: 1900 x 1600 device pixels
        f = s.wait_frame(lambda f: f["w"] > 512, since=0)
        assert f["w"] == 1200 and abs(f["h"] - 1200 * h / w) <= 1, f   # the long side capped, aspect kept
        assert s.server.state.scene.size == (f["w"], f["h"])
        # the canvas fills the view at its CSS size, whatever its pixel count
        box = s.page.locator("#view").bounding_box()
        assert (round(box["width"]), round(box["height"])) == (round(w), round(h))
        # the scale bar: its length in CSS pixels times the world size of one is its label
        cam = s.server.state.camera
        dist = np.linalg.norm(np.subtract(cam.position, cam.focal_point))
        world_per_css = 2 * dist * np.tan(np.radians(cam.fov) / 2) / h
        bar = s.page.locator("#scalebar .bar").bounding_box()["width"]
        label = float(s.page.locator("#scalebar .label").inner_text().split()[0])
        assert abs(bar * world_per_css - label) <= 0.02 * label, (bar, world_per_css, label)
    finally:
        s.close()


def test_moving_frames_use_the_interaction_scale(phantom):
    s = phantom
    page = s.page
    full = s.wait_frame(lambda f: f["w"] > 512, since=0)
    page.evaluate("""() => { const e = document.getElementById('scale'); e.value = 0.5;
                             e.dispatchEvent(new Event('input')); }""")
    page.wait_for_timeout(300)
    n = s.count()
    box = page.locator("#view").bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(x, y)
    page.mouse.down()
    moving = []
    for i in range(40):                                     # a slow drag: about 2 s of motion
        page.mouse.move(x + 4 * i, y + i)
        page.wait_for_timeout(50)
        moving = [f for f in s.frames() if f["n"] > n and f["level"] == 0]
        if len(moving) >= 2:
            break
    page.mouse.up()
    assert moving, "frames while moving are coarse"
    for f in moving:
        assert (f["w"], f["h"]) == (round(full["w"] * 0.5), round(full["h"] * 0.5)), (f, full)
    still = s.wait_frame(lambda f: True, since=moving[-1]["n"])   # and the still frame after it is full size
    assert (still["w"], still["h"]) == (full["w"], full["h"])


def test_a_clip_plane_moves_along_its_normal_and_turns_with_the_view():
    s = Served(two_materials(), viewport=(1000, 700))
    try:
        page = s.page
        s.click("#views button[data-view='−y']", lambda f: f["seq"] >= 1)  # +x to the right of the screen
        s.click("#clip-add")
        s.click("#clip-list .plane button[data-n='x']")  # keep x >= 0
        _, right0 = material_sides(s.pixels())
        # alt-drag to the right: the plane moves along +x by about the dragged world length
        box = page.locator("#view").bounding_box()
        x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        cam = s.server.state.camera
        dist = np.linalg.norm(np.subtract(cam.position, cam.focal_point))
        world_per_css = 2 * dist * np.tan(np.radians(cam.fov) / 2) / box["height"]
        n = s.count()
        page.keyboard.down("Alt")
        page.mouse.move(x, y)
        page.mouse.down()
        page.mouse.move(x + 60, y, steps=6)
        page.mouse.up()
        page.keyboard.up("Alt")
        s.wait_frame(lambda f: True, since=n)
        page.wait_for_timeout(300)
        ((point, normal),) = s.server.state.scene.clip_planes
        assert np.allclose(normal, (1, 0, 0)) and s.server.state.camera == cam, "a drag on a plane does not turn"
        assert abs(point[0] - 60 * world_per_css) <= 0.05 * 60 * world_per_css and abs(point[1]) + abs(point[2]) < 1e-9
        _, right1 = material_sides(s.pixels())
        assert right1 < 0.9 * right0, (right0, right1)   # less of the kept material is left
        # "view": the plane turns to face along the view direction, at the same offset from the centre
        page.locator("#stage").focus()
        for _ in range(6):
            page.keyboard.press("ArrowLeft")
        page.wait_for_timeout(300)
        s.click("#clip-list .plane button[data-n='view']")
        cam = s.server.state.camera
        f = np.subtract(cam.focal_point, cam.position)
        f /= np.linalg.norm(f)
        ((point2, normal2),) = s.server.state.scene.clip_planes
        assert np.allclose(normal2, f, atol=1e-9), (normal2, f)
        assert np.isclose(np.dot(point2, f), point[0], atol=1e-9)   # the centre is the world origin
    finally:
        s.close()

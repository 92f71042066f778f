"""``diaphane.Viewer``: the viewer in a notebook cell.  A notebook executed
headless with nbclient creates a Viewer, sets a camera and gets a snapshot
equal to diaphane.render of the same scene; the Python side reads and sets
the camera, transfer function, clip planes and time, and an open page follows
what Python sets."""

from __future__ import annotations

import json
import shutil
import time

import numpy as np
import pytest

import diaphane
from diaphane.errors import SceneError
from diaphane.io.series import ArraySeries

pytest.importorskip("aiohttp", reason="pip install aiohttp (the serve extra) to run the viewer's server")


def test_a_notebook_gets_the_snapshot_diaphane_render_gives(tmp_path):
    nbformat = pytest.importorskip("nbformat", reason="pip install nbclient ipykernel (requirements-dev.txt)")
    nbclient = pytest.importorskip("nbclient", reason="pip install nbclient ipykernel (requirements-dev.txt)")
    pytest.importorskip("ipykernel", reason="pip install ipykernel (requirements-dev.txt)")
    cells = [
        "import json\nimport numpy as np\nimport diaphane\n"
        "vol = diaphane.datasets.marschner_lobb(32)\n"
        "v = diaphane.Viewer(vol, early_termination=None)\nv",
        "cam = diaphane.Camera.fit(vol, azimuth=65, elevation=-15)\n"
        "v.camera = cam\n"
        "img = v.snapshot(96, 72)\n"
        "ref = diaphane.render(vol, scene=v.scene.replace(width=96, height=72))\n"
        "v.clip_planes = [((0, 0, 0), (1, 0, 0))]\n"
        "cut = v.snapshot(96, 72)\n"
        "cut_ref = diaphane.render(vol, scene=v.scene.replace(width=96, height=72))\n"
        "print(json.dumps({'camera': v.camera == cam, 'size': list(img.rgba.shape),\n"
        "                  'diff': float(np.abs(img.rgba - ref.rgba).max()),\n"
        "                  'cut_diff': float(np.abs(cut.rgba - cut_ref.rgba).max()),\n"
        "                  'cut_changes': float(np.abs(cut.rgba - img.rgba).max())}))\n"
        "v.close()",
    ]
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(c) for c in cells])
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    shown = nb.cells[0].outputs[0]["data"]
    assert "<iframe" in shown["text/html"] and "token=" in shown["text/html"]
    got = json.loads(nb.cells[1].outputs[0]["text"])
    assert got["camera"] and got["size"] == [72, 96, 4]
    assert got["diff"] <= 1 / 255 and got["cut_diff"] <= 1 / 255
    assert got["cut_changes"] > 0.05


def test_the_python_side_reads_and_sets_the_state(tmp_path):
    arr = diaphane.datasets.time_varying_array(20, 4)
    with diaphane.Viewer(ArraySeries(arr), method="mip") as v:
        assert v.n_steps == 4 and v.time == 0 and v.scene.method == "mip"
        v.time = 2
        img = v.snapshot(40, 30)
        ref = diaphane.render(diaphane.Volume(arr[2]), scene=v.scene.replace(width=40, height=30))
        assert np.abs(img.rgba - ref.rgba).max() <= 1 / 255
        for bad in (4, -1, 1.5, True):
            with pytest.raises(SceneError, match="time step"):
                v.time = bad
        with pytest.raises(SceneError, match="camera must be"):
            v.camera = "front"
        with pytest.raises(SceneError, match="at most 6"):
            v.clip_planes = [((0, 0, 0), (0, 0, 1))] * 7
        tf = diaphane.TransferFunction.preset("hot", (0, 1), "linear", 0.4)
        v.transfer_function = tf
        assert v.transfer_function == tf
        assert "<iframe" in v._repr_html_() and v.url in repr(v)
        # a frame that cannot render is an error of the snapshot, and the viewer goes on
        v._server.set_scene(renderer="projection", shading=True)
        with pytest.raises(SceneError, match="shading is not available for cell projection"):
            v.snapshot(16, 16)
        v._server.set_scene(renderer="cpu", shading=False)
        assert v.snapshot(16, 16).rgba.shape == (16, 16, 4)
    with pytest.raises(SceneError, match="closed"):
        v.snapshot()
    np.save(tmp_path / "vol.npy", arr[0])
    with diaphane.Viewer(str(tmp_path / "vol.npy"), diaphane.TransferFunction.default((0, 1))) as v:
        assert v.n_steps == 1 and v.scene.transfer_function == diaphane.TransferFunction.default((0, 1))
    with pytest.raises(SceneError, match="unknown option.*colour"):
        diaphane.Viewer(diaphane.datasets.marschner_lobb(8), colour="red")


def test_an_open_page_follows_what_python_sets():
    sync_api = pytest.importorskip("playwright.sync_api", reason="pip install playwright (the Python package)")
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("no chromium on PATH (apt-get install chromium)")
    vol = diaphane.datasets.marschner_lobb(24)
    with diaphane.Viewer(vol) as v, sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=["--headless", "--no-sandbox", "--disable-gpu",
                                                                    "--disable-quic"])
        page = browser.new_page(viewport={"width": 900, "height": 600})
        page.goto(v.url)
        page.wait_for_function("window.diaphane && window.diaphane.frames.length >= 1", timeout=30000)
        cam = diaphane.Camera.fit(vol, azimuth=-120, elevation=40)
        v.camera = cam
        v.clip_planes = [((0, 0, 0), (0, 0, -1))]
        t0 = time.monotonic()
        while time.monotonic() - t0 < 30:
            st = page.evaluate("window.diaphane.state()")
            if st["clip_planes"]:
                break
            page.wait_for_timeout(100)
        assert st["clip_planes"] == [[[0, 0, 0], [0, 0, -1]]], "the page shows the plane Python set"
        assert st["camera"]["position"] == list(cam.position)
        assert page.locator("#clip-list .plane").count() == 1
        # a turn in the page is what Python reads
        box = page.locator("#view").bounding_box()
        page.mouse.move(box["x"] + 200, box["y"] + 200)
        page.mouse.down()
        page.mouse.move(box["x"] + 260, box["y"] + 210, steps=5)
        page.mouse.up()
        page.wait_for_timeout(500)
        assert v.camera != cam and v.camera.focal_point == cam.focal_point
        browser.close()

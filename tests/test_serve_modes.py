"""`diaphane serve` through the drivers under a real `mpiexec`: the sort-first
console keeps its balancer across interactive frames, and a time series is
served by processor groups that a viewer can steer while it plays."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

import diaphane

websockets = pytest.importorskip("websockets", reason="pip install websockets for the protocol tests")
pytest.importorskip("aiohttp", reason="pip install aiohttp to run the server")

from diaphane.telemetry import read_jsonl  # noqa: E402
from diaphane.view import protocol  # noqa: E402
from diaphane.view.state import viewer_tf  # noqa: E402

from conftest import MPIEXEC, mpi_missing  # noqa: E402

pytestmark = pytest.mark.mpi


if mpi_missing():
    pytestmark = [pytestmark, pytest.mark.skip(reason=mpi_missing())]


class Served:
    """`mpiexec -n N diaphane serve ...` and the URL it printed."""

    def __init__(self, n, *args):
        exe = MPIEXEC if os.path.exists(MPIEXEC) else shutil.which("mpiexec")
        self.p = subprocess.Popen([exe, "-n", str(n), sys.executable, "-m", "diaphane", "serve", "--port", "0",
                                   *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  env=dict(os.environ, RAYON_NUM_THREADS="1"))
        line = self.p.stdout.readline()
        if not line.startswith("diaphane viewer:"):
            self.stop()
            raise AssertionError(f"no URL printed: {line!r} {self.p.stderr.read()[-2000:]}")
        url = line.split()[2]
        self.port, self.token = url.split(":")[2].split("/")[0], url.split("token=")[1]

    def stop(self):
        self.p.terminate()
        try:
            self.p.wait(10)
        except subprocess.TimeoutExpired:
            self.p.kill()

    async def connect(self):
        ws = await websockets.connect(f"ws://127.0.0.1:{self.port}/ws?token={self.token}", max_size=None)
        info = json.loads(await ws.recv())
        return ws, info


async def frame(ws, pred=lambda f: True, timeout=60.0):
    """The next whole frame (all its pieces) that satisfies ``pred``."""
    deadline = time.monotonic() + timeout
    pieces: dict[int, list] = {}
    while True:
        m = await asyncio.wait_for(ws.recv(), max(0.1, deadline - time.monotonic()))
        if isinstance(m, str):
            continue
        f = protocol.unpack_frame(m)
        got = pieces.setdefault(f["frame"], [])
        got.append(f)
        if len(got) == f["pieces"]:
            del pieces[f["frame"]]
            if pred(f):
                return got


def assemble(pieces):
    f0 = pieces[0]
    img = np.zeros((f0["full_h"], f0["full_w"], 3), np.uint8)
    for f in pieces:
        img[f["y"]:f["y"] + f["h"], f["x"]:f["x"] + f["w"]] = np.frombuffer(f["payload"], np.uint8).reshape(
            f["h"], f["w"], 3)
    return img


def camera_msg(cam, seq, interacting=True):
    return json.dumps({"type": "camera", "seq": seq, "position": list(cam.position),
                       "focal_point": list(cam.focal_point), "view_up": list(cam.view_up), "fov": cam.fov,
                       "interacting": interacting})


def test_sort_first_serve_keeps_its_balancer_across_interactive_frames(tmp_path):
    """A worker three times slower gets a shrinking strip while a person turns
    the view: the console and its estimate live for the whole session."""
    tel = tmp_path / "serve.jsonl"
    srv = Served(3, "--demo", "marschner-lobb", "--demo-size", 48, "--parallel", "sort-first", "--scheme",
                 "pipelined", "--slow", "2:3", "--alpha", 0.6, "--size", "96x96", "--telemetry", tel)
    try:
        async def body():
            ws, info = await srv.connect()
            cam = diaphane.Camera.from_dict(info["state"]["camera"])
            await frame(ws)
            for i in range(30):
                cam = cam.orbit(4, 0)
                await ws.send(camera_msg(cam, 10 + i))
                await frame(ws, lambda f, s=10 + i: f["seq"] >= s)
            await ws.close()

        asyncio.run(asyncio.wait_for(body(), 240))
    finally:
        srv.stop()
    console = [r for r in read_jsonl(tel) if r["rank"] == 0]
    assert len(console) >= 30
    assert all(r["mode"] == "sort-first" and len(r["shares"]) == 2 for r in console)
    ids = [r["frame"] for r in console]
    assert ids == sorted(set(ids)), "frame ids are unique and increasing"
    first = console[0]["shares"][1]
    last = np.mean([r["shares"][1] for r in console[-5:]])
    assert abs(first - 0.5) < 0.05, first
    # a 3x slower worker converges toward a quarter of the rows
    assert last < 0.36 and last < first - 0.12, (first, last)


@pytest.fixture(scope="module")
def series_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    arr = diaphane.datasets.time_varying_array(24, 6)
    for t in range(arr.shape[0]):
        np.save(d / f"step_{t:02d}.npy", arr[t])
    return d, arr


def test_groups_serve_a_series_and_steer_it_while_playing(series_files, tmp_path):
    folder, arr = series_files
    tel = tmp_path / "groups.jsonl"
    W, H = 64, 48
    srv = Served(4, str(folder / "step_*.npy"), "--groups", 2, "--size", f"{W}x{H}", "--early-termination",
                 "off", "--telemetry", tel)
    try:
        async def body():
            ws, info = await srv.connect()
            assert info["n_steps"] == 6
            await ws.send(json.dumps({"type": "settings", "codec": "raw", "seq": 1}))
            await frame(ws, lambda f: f["seq"] >= 1)
            await ws.send(json.dumps({"type": "play", "playing": True, "fps": 15, "seq": 2}))
            playing = [await frame(ws, lambda f: f["seq"] >= 2) for _ in range(8)]
            cam = diaphane.Camera.from_dict(info["state"]["camera"]).orbit(70, 10)
            await ws.send(camera_msg(cam, 3, interacting=False))
            after = []
            for _ in range(6):
                after.append(await frame(ws))
            # the time slider while playing, then pause
            await ws.send(json.dumps({"type": "play", "playing": False, "seq": 4}))
            await ws.send(json.dumps({"type": "time", "step": 4, "seq": 5}))
            still = await frame(ws, lambda f: f["seq"] >= 5)
            await ws.close()
            return info, playing, after, cam, still

        info, playing, after, cam, still = asyncio.run(asyncio.wait_for(body(), 240))
    finally:
        srv.stop()
    steps = [p[0]["time_step"] for p in playing]
    assert len(set(steps)) >= 5 and {0, 5} <= set(steps) | {0}, steps  # it plays, and loops
    # frames in flight when the change arrived (at most one per group) may still show the old camera;
    # the first frame rendered after it, or the next, shows the new one
    seqs = [p[0]["seq"] for p in after]
    first_new = next(i for i, s in enumerate(seqs) if s >= 3)
    assert first_new <= 3, seqs
    assert all(s >= 3 for s in seqs[first_new:]), "the change stays"
    st = info["state"]
    tf = viewer_tf(st["colormap"], st["opacities"], st["domain"])
    for p in after[first_new:] + [still]:
        t = p[0]["time_step"]
        cam_p = cam
        ref = diaphane.render(diaphane.Volume(arr[t]), cam_p, tf, W, H, early_termination=None)
        got = assemble(p)
        assert np.abs(got.astype(int) - ref.to_uint8(st["background"]).astype(int)).max() <= 1, t
    assert still[0]["time_step"] == 4
    recs = read_jsonl(tel)
    assert {r["group"] for r in recs} == {0, 1} and all(r["mode"] == "groups" for r in recs)
    ids = sorted({r["frame"] for r in recs})
    assert ids == list(range(ids[0], ids[0] + len(ids))), "frame ids are unique and increasing across groups"

"""The viewer protocol, tested with a Python WebSocket client: frames follow the
camera and equal a direct render; bad messages get errors and change nothing;
tokens are required; a client that never reads does not stall the others."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np
import pytest

import diaphane

websockets = pytest.importorskip("websockets", reason="pip install websockets for the protocol tests")
pytest.importorskip("aiohttp", reason="pip install aiohttp to run the server")

from diaphane.io.series import ArraySeries  # noqa: E402
from diaphane.view import protocol  # noqa: E402
from diaphane.view.server import Server
from diaphane.view.state import domain_info as volume_info, initial_state  # noqa: E402
from diaphane.drivers import open_driver  # noqa: E402
from diaphane.transport import SelfComm  # noqa: E402


class Running:
    def __init__(self, engine, like, size=(128, 128), token="s3cret", **kw):
        self.state = initial_state(like, size)
        self.server = Server(engine, self.state, volume_info(like), port=0, token=token, **kw)
        ready = threading.Event()
        self.thread = threading.Thread(target=lambda: asyncio.run(self.server.run(ready, announce=lambda m: None)),
                                       daemon=True)
        self.thread.start()
        assert ready.wait(10)
        self.url = f"ws://127.0.0.1:{self.server.port}/ws"
        self.http = f"http://127.0.0.1:{self.server.port}"

    def stop(self):
        self.server.stop.set()
        self.thread.join(5)


@pytest.fixture
def running():
    vol = diaphane.datasets.marschner_lobb(48)
    r = Running(open_driver(SelfComm(), vol), vol)
    r.volume = vol
    yield r
    r.stop()


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 60))


async def connect(r, token="s3cret"):
    ws = await websockets.connect(f"{r.url}?token={token}", max_size=None)
    info = json.loads(await ws.recv())
    assert info["type"] == "info"
    return ws, info


async def next_frame(ws, pred=lambda f: True, timeout=20.0):
    deadline = time.monotonic() + timeout
    while True:
        m = await asyncio.wait_for(ws.recv(), max(0.1, deadline - time.monotonic()))
        if isinstance(m, str):
            continue
        f = protocol.unpack_frame(m)
        if pred(f):
            return f


def camera_msg(cam, seq, interacting=False):
    return json.dumps({"type": "camera", "seq": seq, "position": list(cam.position),
                       "focal_point": list(cam.focal_point), "view_up": list(cam.view_up), "fov": cam.fov,
                       "interacting": interacting})


def test_camera_change_gives_the_direct_render(running):
    async def body():
        ws, info = await connect(running)
        first = await next_frame(ws)
        assert first["full_w"] == 128 and first["level"] == 1
        await ws.send(json.dumps({"type": "settings", "codec": "raw", "seq": 1}))
        before = await next_frame(ws, lambda f: f["seq"] >= 1 and f["level"] == 1)
        cam = running.state.camera.orbit(50, 15)
        await ws.send(camera_msg(cam, 2))
        after = await next_frame(ws, lambda f: f["seq"] >= 2 and f["level"] == 1)
        await ws.close()
        return before, after

    before, after = run(body())
    a = np.frombuffer(before["payload"], np.uint8).reshape(128, 128, 3)
    b = np.frombuffer(after["payload"], np.uint8).reshape(128, 128, 3)
    assert not np.array_equal(a, b), "the frame must change with the camera"
    st = running.server.state
    ref = diaphane.render(running.volume, st.camera, st.transfer_function(), 128, 128, step=st.step)
    assert np.array_equal(b, ref.to_uint8(st.background))


def test_moving_frames_are_small_jpegs_and_still_frames_refine(running):
    async def body():
        ws, _ = await connect(running)
        await ws.send(json.dumps({"type": "settings", "size": [256, 256], "interaction_scale": 0.5, "seq": 1}))
        await next_frame(ws, lambda f: f["seq"] >= 1 and f["level"] == 1)
        cam = running.state.camera
        for i in range(5):
            cam = cam.orbit(3, 0)
            await ws.send(camera_msg(cam, 10 + i, interacting=True))
            await asyncio.sleep(0.01)
        moving = await next_frame(ws, lambda f: f["seq"] >= 10 and f["level"] == 0)
        still = await next_frame(ws, lambda f: f["seq"] >= 14 and f["level"] == 1)
        await ws.close()
        return moving, still

    moving, still = run(body())
    assert moving["codec"] == "jpeg" and (moving["full_w"], moving["full_h"]) == (128, 128)
    assert moving["payload"][:2] == b"\xff\xd8"
    assert still["codec"] == "png" and (still["full_w"], still["full_h"]) == (256, 256)


@pytest.mark.parametrize("message, words", [
    ("{not json", "not valid JSON"),
    ("[1, 2]", "JSON object"),
    ('{"type": "teleport"}', "unknown message type"),
    ('{"type": "camera", "position": [0, 0, 0]}', "missing field"),
    ('{"type": "camera", "position": [0, 0], "focal_point": [0, 0, 1], "view_up": [0, 0, 1]}', "3 numbers"),
    ('{"type": "camera", "position": [0, 0, 0], "focal_point": [0, 0, 0], "view_up": [0, 0, 1]}', "coincide"),
    ('{"type": "settings", "step": 0}', "step"),
    ('{"type": "settings", "method": "xray-vision"}', "xray-vision"),
    ('{"type": "settings", "size": [1, 99999]}', "size"),
    ('{"type": "settings", "path": "/etc/passwd"}', "unknown field"),
    ('{"type": "tf", "colormap": "viridis", "opacities": [[0, 2]], "domain": [0, 1]}', "[0, 1]"),
    ('{"type": "tf", "colormap": "nope", "opacities": [[0, 0.2]], "domain": [0, 1]}', "colormap"),
    ('{"type": "time", "step": 5}', "time step"),
    ("x" * (protocol.MAX_MESSAGE + 10), "exceeds"),
])
def test_invalid_messages_get_errors_and_change_nothing(running, message, words):
    async def body():
        ws, _ = await connect(running)
        await next_frame(ws)
        before = running.server.state
        await ws.send(message)
        while True:
            m = await asyncio.wait_for(ws.recv(), 10)
            if isinstance(m, str):
                reply = json.loads(m)
                break
        assert running.server.state == before
        await ws.send(json.dumps({"type": "ping", "seq": 99, "t": 1.0}))
        while True:
            m = await asyncio.wait_for(ws.recv(), 10)
            if isinstance(m, str) and json.loads(m)["type"] == "pong":
                break
        await ws.close()
        return reply

    reply = run(body())
    assert reply["type"] == "error" and words in reply["message"], reply


def test_binary_messages_are_refused(running):
    async def body():
        ws, _ = await connect(running)
        await ws.send(b"\x00\x01")
        while True:
            m = await asyncio.wait_for(ws.recv(), 10)
            if isinstance(m, str):
                await ws.close()
                return json.loads(m)

    assert "binary" in run(body())["message"]


def test_tokens_are_required_and_only_packaged_files_are_served(running):
    async def refused(token):
        with pytest.raises(Exception) as info:
            await websockets.connect(f"{running.url}?token={token}" if token is not None else running.url)
        return str(info.value)

    assert "403" in run(refused("wrong"))
    assert "403" in run(refused(None))
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(f"{running.http}/api/info")
    assert e.value.code == 403
    ok = json.load(urllib.request.urlopen(f"{running.http}/api/info?token=s3cret"))
    assert ok["dims"] == [48, 48, 48]
    page = urllib.request.urlopen(f"{running.http}/").read()
    assert b'id="view"' in page
    for bad in ("/..%2F..%2Fpyproject.toml", "/app.py", "/%2e%2e/cli.py", "/etc/passwd"):
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(f"{running.http}{bad}")
        assert e.value.code == 404, bad


def test_a_client_that_never_reads_does_not_stall_the_other(running):
    async def body():
        lazy, _ = await connect(running)  # never reads again
        active, _ = await connect(running)
        await active.send(json.dumps({"type": "settings", "size": [256, 256], "seq": 1}))
        cam = running.state.camera
        got, t0 = 0, time.monotonic()
        while time.monotonic() - t0 < 3.0:
            cam = cam.orbit(4, 0)
            await active.send(camera_msg(cam, 100 + got, interacting=True))
            await next_frame(active)
            got += 1
        await active.close()
        await lazy.close()
        return got

    got = run(body())
    assert got >= 10, f"only {got} frames in 3 s with a stalled client connected"
    assert running.server.stats["frames"] >= got


def test_time_steps_and_playback():
    arr = diaphane.datasets.time_varying_array(24, 5)
    ser = ArraySeries(arr)
    like = type("D", (), {"bounds": ((0, 0, 0), (23, 23, 23)), "value_range": ser.value_range(), "dims": ser.dims,
                          "spacing": ser.spacing, "origin": ser.origin, "name": "series"})()
    r = Running(open_driver(SelfComm(), ser), like, size=(64, 64))
    try:
        async def body():
            ws, info = await connect(r)
            assert info["n_steps"] == 5
            await ws.send(json.dumps({"type": "settings", "codec": "raw", "seq": 1}))
            await ws.send(json.dumps({"type": "time", "step": 3, "seq": 2}))
            f = await next_frame(ws, lambda f: f["seq"] >= 2 and f["level"] == 1)
            assert f["time_step"] == 3
            await ws.send(json.dumps({"type": "play", "playing": True, "fps": 20, "seq": 3}))
            seen = set()
            t0 = time.monotonic()
            while len(seen) < 5 and time.monotonic() - t0 < 15:
                seen.add((await next_frame(ws))["time_step"])
            await ws.close()
            return f, seen

        f, seen = run(body())
        assert seen == {0, 1, 2, 3, 4}
        img = np.frombuffer(f["payload"], np.uint8).reshape(64, 64, 3)
        st = r.server.state
        ref = diaphane.render(diaphane.Volume(arr[3]), st.camera, st.transfer_function(), 64, 64, step=st.step)
        assert np.array_equal(img, ref.to_uint8(st.background))
    finally:
        r.stop()


def test_serve_command_prints_the_url_with_a_token():
    p = subprocess.Popen([sys.executable, "-m", "diaphane", "serve", "--demo", "marschner-lobb", "--demo-size", "32",
                          "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stdout.readline()
        assert line.startswith("diaphane viewer: http://127.0.0.1:") and "?token=" in line, line
        url = line.split()[-1]
        assert b'id="view"' in urllib.request.urlopen(url).read()
    finally:
        p.terminate()
        p.wait(10)

"""The viewer's controls without a browser: frame sizes capped by the server's
maximum, clip planes, presets, scene and transfer-function files, snapshots at
a chosen size, the state every viewer is told, and the orientation the info
message carries."""

from __future__ import annotations

import asyncio
import json
import os
import sys
import time
from dataclasses import replace

import numpy as np
import pytest

import diaphane
from diaphane.errors import SceneError

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from test_server import Running, websockets  # noqa: E402  (its skips apply here too)

from diaphane.drivers import open_driver  # noqa: E402
from diaphane.transport import SelfComm  # noqa: E402
from diaphane.view import protocol  # noqa: E402
from diaphane.view.frames import encode_rgb  # noqa: E402
from diaphane.view.controls import fit_size, orientation_info, preset_names  # noqa: E402
from diaphane.view.state import domain_info, initial_state  # noqa: E402


def test_frame_sizes_keep_their_aspect_under_the_maximum():
    assert fit_size(950, 800, 2048) == (950, 800)
    assert fit_size(4000, 2000, 2048) == (2048, 1024)
    assert fit_size(1000, 3000, 600) == (200, 600)
    vol = diaphane.datasets.marschner_lobb(16)
    st = replace(initial_state(vol, (64, 64)), max_size=500)
    new, moving = st.apply(protocol.parse(json.dumps({"type": "settings", "size": [1900, 1000]})), 1)
    assert new.scene.size == (500, 263) and moving


def test_clip_preset_and_tf_messages_change_the_scene():
    vol = diaphane.datasets.marschner_lobb(16)
    st = initial_state(vol, (64, 64))
    msg = protocol.parse(json.dumps({"type": "clip", "planes": [[0, 0, 0, 0, 0, 1], [0.1, 0, 0, -1, 0, 0]]}))
    new, _ = st.apply(msg, 1)
    assert new.scene.clip_planes == (((0.0, 0.0, 0.0), (0.0, 0.0, 1.0)), ((0.1, 0.0, 0.0), (-1.0, 0.0, 0.0)))
    assert new.to_dict()["clip_planes"] == [[[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]], [[0.1, 0.0, 0.0], [-1.0, 0.0, 0.0]]]
    with pytest.raises(SceneError, match="normal is zero"):
        st.apply(protocol.parse(json.dumps({"type": "clip", "planes": [[0, 0, 0, 0, 0, 0]]})), 1)
    with pytest.raises(protocol.ProtocolError, match="at most 6"):
        protocol.parse(json.dumps({"type": "clip", "planes": [[0, 0, 0, 0, 0, 1]] * 7}))
    for name in preset_names():
        new, _ = st.apply(protocol.parse(json.dumps({"type": "preset", "name": name, "colormap": "magma"})), 1, vol)
        assert new.scene.transfer_function.domain == st.scene.transfer_function.domain
        if name == "bands":
            assert new.colormap == "magma" and len(new.scene.transfer_function.opacities) == 11
    with pytest.raises(SceneError, match="unknown preset 'nope'; choose one of ramp"):
        st.apply(protocol.parse(json.dumps({"type": "preset", "name": "nope"})), 1, vol)
    assert {"ct-bone", "mr-brain"} <= set(preset_names())
    new, _ = st.apply(protocol.parse(json.dumps({"type": "preset", "name": "ct-mip"})), 1, vol)
    assert new.scene.method == "mip" and new.scene.transfer_function == diaphane.TransferFunction.preset("ct-mip", vol)
    # a preset file, built for the data as `--preset FILE.json` builds it
    from diaphane.model.presets import Preset
    mine = Preset("mine", "", "percentile", [(0, 1, 0, 0), (100, 0, 0, 1)], [(0, 0), (50, 0), (100, 0.5)],
                  method="mip")
    new, _ = st.apply(protocol.parse(json.dumps({"type": "preset", "file": mine.to_dict()})), 1, vol)
    assert new.scene.transfer_function == mine.build(vol) and new.scene.method == "mip"
    with pytest.raises(SceneError, match="preset file: missing field 'units'"):
        st.apply(protocol.parse(json.dumps({"type": "preset", "file": {"diaphane_preset": 1, "name": "x"}})), 1, vol)
    for both in ({}, {"name": "ramp", "file": mine.to_dict()}):
        with pytest.raises(protocol.ProtocolError, match="give a name or a file"):
            protocol.parse(json.dumps({"type": "preset", **both}))
    colors = [[-1, 1, 0, 0], [0.5, 0, 1, 0], [2, 0, 0, 1]]
    new, _ = st.apply(protocol.parse(json.dumps({"type": "tf", "colors": colors, "opacities": [[-1, 0], [2, 0.4]],
                                                 "domain": [-1, 2], "name": "mine"})), 1)
    tf = new.scene.transfer_function
    assert tf.colors == [tuple(map(float, c)) for c in colors] and tf.name == "mine" and tf.domain == (-1, 2)
    with pytest.raises(protocol.ProtocolError, match="give colormap or colors"):
        protocol.parse(json.dumps({"type": "tf", "opacities": [[0, 0]], "domain": [0, 1]}))


def test_jitter_and_preintegration_switch_from_the_panel():
    vol = diaphane.datasets.marschner_lobb(24)
    st = initial_state(vol, (48, 40))
    new, moving = st.apply(protocol.parse(json.dumps({"type": "settings", "jitter": True, "preintegrated": True})), 1)
    assert new.scene.jitter and new.scene.preintegrated and not moving
    echo = new.to_dict()
    assert echo["jitter"] is True and echo["preintegrated"] is True
    # the frames the viewer renders are those of render() with the same options
    with open_driver(SelfComm(), vol) as driver:
        got = driver.frame(new.scene)
    want = diaphane.render(vol, new.scene.camera, new.scene.transfer_function, 48, 40, step=new.scene.step,
                           shading=new.scene.shading, jitter=True, preintegrated=True)
    assert np.abs(got.rgba - want.rgba).max() <= 1e-6
    # a projection turns pre-integration off (the echo tells the panel); asking for both is refused
    mip, _ = new.apply(protocol.parse(json.dumps({"type": "settings", "method": "mip"})), 1)
    assert mip.scene.method == "mip" and not mip.scene.preintegrated and mip.scene.jitter
    assert mip.to_dict()["preintegrated"] is False
    with pytest.raises(SceneError, match="needs method='composite'"):
        mip.apply(protocol.parse(json.dumps({"type": "settings", "preintegrated": True})), 1)
    with pytest.raises(protocol.ProtocolError, match="jitter"):
        protocol.parse(json.dumps({"type": "settings", "jitter": "yes"}))


def test_a_scene_file_loads_at_the_view_size_and_bad_ones_are_named(tmp_path):
    vol = diaphane.datasets.marschner_lobb(16)
    st = initial_state(vol, (96, 64))
    saved = diaphane.Scene(diaphane.Camera.fit(vol, 70, 10), diaphane.TransferFunction.preset("hot", (0, 1)), 800, 600,
                           method="mip", clip_planes=[((0, 0, 0), (1, 1, 0))])
    new, _ = st.apply(protocol.parse(json.dumps({"type": "scene", "scene": saved.to_dict()})), 1)
    assert new.scene == saved.replace(width=96, height=64)
    bad = saved.to_dict()
    bad["settings"]["step"] = "fine"
    with pytest.raises(SceneError, match="scene file: settings.step has the wrong type"):
        st.apply(protocol.parse(json.dumps({"type": "scene", "scene": bad})), 1)
    later = saved.replace(time_step=3).to_dict()
    with pytest.raises(SceneError, match="time_step 3 out of range"):
        st.apply(protocol.parse(json.dumps({"type": "scene", "scene": later})), 2)


def test_the_info_message_carries_the_orientation(tmp_path):
    nib = pytest.importorskip("nibabel", reason="pip install nibabel to write a NIfTI file")
    arr = np.zeros((6, 7, 8), np.float32)  # nibabel's (x, y, z)
    nib.save(nib.Nifti1Image(arr, np.diag([2.0, 2.0, 3.0, 1.0])), str(tmp_path / "a.nii"))
    np.save(tmp_path / "a.npy", arr)
    src = diaphane.io.open_source(str(tmp_path / "a.nii"))
    o = orientation_info(src, src)
    assert o["anatomical"] and o["space"] == "RAS" and o["units"] == "mm"
    assert o["direction"] == [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    npy = diaphane.io.open_source(str(tmp_path / "a.npy"))
    assert not orientation_info(npy, npy)["anatomical"]
    info = domain_info(diaphane.datasets.marschner_lobb(8), None, npy)
    assert info["orientation"]["anatomical"] is False and info["presets"] == preset_names()


@pytest.fixture
def running():
    vol = diaphane.datasets.marschner_lobb(32)
    r = Running(open_driver(SelfComm(), vol), vol, size=(96, 64), token="t")
    r.volume = vol
    r.url += "?token=t"
    yield r
    r.stop()


async def recv_until(ws, pred, timeout=30.0):
    deadline = time.monotonic() + timeout
    while True:
        m = await asyncio.wait_for(ws.recv(), max(0.1, deadline - time.monotonic()))
        got = json.loads(m) if isinstance(m, str) else protocol.unpack_frame(m)
        if pred(got):
            return got


def test_export_snapshot_and_the_state_echo(running, tmp_path):
    async def body():
        a = await websockets.connect(running.url, max_size=None)
        b = await websockets.connect(running.url, max_size=None)
        for ws in (a, b):
            assert json.loads(await ws.recv())["type"] == "info"
        await a.send(json.dumps({"type": "export", "what": "scene", "seq": 1}))
        scene = await recv_until(a, lambda m: m.get("type") == "export")
        await a.send(json.dumps({"type": "export", "what": "transfer_function", "seq": 2}))
        tf = await recv_until(a, lambda m: m.get("type") == "export")
        await a.send(json.dumps({"type": "snapshot", "width": 160, "height": 120, "seq": 3}))
        snap = await recv_until(a, lambda m: m.get("level") == 2)
        await a.send(json.dumps({"type": "preset", "name": "high", "colormap": "bone", "seq": 4}))
        echoed = await recv_until(b, lambda m: m.get("type") == "state")
        try:  # b never asked for a snapshot: it gets none
            await recv_until(b, lambda m: m.get("level") == 2, timeout=1.5)
            stray = True
        except asyncio.TimeoutError:
            stray = False
        await a.close()
        await b.close()
        return scene, tf, snap, echoed, stray

    scene, tf, snap, echoed, stray = asyncio.run(body())
    st = running.server.state
    loaded = diaphane.Scene.from_dict(scene["data"])
    assert loaded.camera == initial_state(running.volume, (96, 64)).camera and loaded.size == (96, 64)
    (tmp_path / "tf.json").write_text(json.dumps(tf["data"]))   # the file the command line reads
    assert diaphane.TransferFunction.load(tmp_path / "tf.json") == loaded.transfer_function
    assert (snap["full_w"], snap["full_h"], snap["codec"], snap["pieces"]) == (160, 120, "png", 1)
    ref = diaphane.render(running.volume, scene=loaded.replace(width=160, height=120))
    # the PNG encoder is deterministic: the same bytes are the same pixels
    assert snap["payload"] == encode_rgb(ref.to_uint8(loaded.background), "png", 0)
    assert echoed["state"]["colormap"] == "bone" and st.scene.transfer_function.name == "bone"
    assert not stray


def test_serve_caps_frames_at_its_max_size_and_takes_clip_planes():
    import subprocess
    p = subprocess.Popen([sys.executable, "-m", "diaphane", "serve", "--demo", "marschner-lobb", "--demo-size", "24",
                          "--port", "0", "--max-size", "300", "--clip", "0,0,0.1,0,0,-1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    try:
        url = p.stdout.readline().split()[-1]
        ws_url = url.replace("http://", "ws://").replace("/?token=", "/ws?token=")

        async def body():
            ws = await websockets.connect(ws_url, max_size=None)
            info = json.loads(await ws.recv())
            await ws.send(json.dumps({"type": "settings", "size": [1000, 500], "seq": 1}))
            f = await recv_until(ws, lambda m: m.get("level") == 1 and m.get("seq", 0) >= 1)
            await ws.close()
            return info, f
        info, f = asyncio.run(body())
        assert info["state"]["max_size"] == 300 and (f["full_w"], f["full_h"]) == (300, 150)
        assert info["state"]["clip_planes"] == [[[0.0, 0.0, 0.1], [0.0, 0.0, -1.0]]]   # serve --clip
    finally:
        p.terminate()
        p.wait(10)
    bad = subprocess.run([sys.executable, "-m", "diaphane", "serve", "--demo", "marschner-lobb", "--max-size", "9"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "--max-size must be in 16..8192" in bad.stderr


def test_a_relay_refuses_what_it_cannot_route_back(running):
    """Exports and snapshots answer the viewer that asked: through a relay (whose
    job applies the viewers' messages) they are refused in one line, not lost."""
    from diaphane.view.relay import Relay
    relay = Relay("a secret")
    for msg in ({"type": "export", "what": "scene"}, {"type": "snapshot", "width": 64, "height": 48}):
        with pytest.raises(SceneError, match=f"{msg['type']}: saving files is not available through a relay"):
            relay.control(protocol.parse(json.dumps(msg)))
        with pytest.raises(SceneError, match="not available through a relay"):
            running.server.apply(protocol.parse(json.dumps(msg)))   # what the job's link calls
    assert not relay.controls.latest, "nothing to replay to a job"

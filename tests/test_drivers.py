"""The drivers: one interface for every mode, state kept across frames, the
same images in every mode, frames in flight, telemetry, and the commands
that go through them."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import diaphane
from diaphane import _native
from diaphane.drivers import MODES, STOP, Source, open_driver
from diaphane.io.series import ArraySeries
from diaphane.telemetry import FIELDS, JsonlWriter, read_jsonl
from diaphane.transport import SelfComm, run_threads

W, H = 48, 40


@pytest.fixture(scope="module")
def vol():
    return diaphane.datasets.marschner_lobb(40)


def scenes_for(vol, n=4, **kw):
    tf = diaphane.TransferFunction.preset("viridis", vol.value_range, "bands", 0.5)
    cam = diaphane.Camera.fit(vol, 20, 25)
    return [diaphane.Scene(cam.orbit(40 * i, 0), tf, W, H, early_termination=None, **kw) for i in range(n)]


def run_mode(mode, n, source, scenes, **options):
    def body(comm):
        with open_driver(comm, source, mode, **options) as d:
            out = d.frames(scenes)
            return out, d.domain
    return run_threads(n, body)[0] if n > 1 else body(SelfComm())


@pytest.mark.parametrize("mode, n", [("single", 1), ("sort-last", 3), ("sort-first", 3), ("sort-last", 1)])
def test_every_mode_gives_the_single_process_images(vol, mode, n):
    scenes = scenes_for(vol)
    images, domain = run_mode(mode, n, vol, scenes)
    assert domain.value_range == vol.value_range and domain.dims == vol.dims
    for s, img in zip(scenes, images):
        ref = diaphane.render(vol, scene=s)
        assert np.abs(img.rgba - ref.rgba).max() <= 1e-5, (mode, n)


def test_groups_give_the_single_process_frames_of_each_step():
    arr = diaphane.datasets.time_varying_array(24, 5)
    ser = ArraySeries(arr)
    tf = diaphane.TransferFunction.preset("inferno", ser.value_range(), "ramp", 0.3)
    cam = diaphane.Camera.fit(diaphane.Volume(arr[0]))
    scenes = [diaphane.Scene(cam, tf, W, H, early_termination=None, time_step=t) for t in (3, 0, 4, 1)]
    for inner in ("sort-last", "sort-first"):
        images, _ = run_mode("groups", 4, ser, scenes, groups=2, inner=inner)
        for s, img in zip(scenes, images):
            ref = diaphane.render(diaphane.Volume(arr[s.time_step]), scene=s)
            assert np.abs(img.rgba - ref.rgba).max() <= 1e-5, (inner, s.time_step)


def test_the_registry_names_every_mode_and_refuses_others(vol):
    assert set(MODES) == {"single", "sort-last", "sort-first", "groups"}
    with pytest.raises(diaphane.SceneError, match="unknown mode 'sort-middle'"):
        open_driver(SelfComm(), vol, "sort-middle")
    with pytest.raises(diaphane.SceneError, match="time series"):
        open_driver(SelfComm(), vol, "groups")


def test_a_driver_keeps_its_state_across_frames(vol):
    """The same bricks (and their macrocell grids) serve every frame; only a new
    transfer function classifies again."""
    scenes = scenes_for(vol, 3)

    def body(comm):
        d = open_driver(comm, vol, "sort-last", balance="static")
        brick = d.brick
        stats = [d.frame(s) for s in scenes[:2]]
        assert d.brick is brick
        d.frame(scenes[2].replace(transfer_function=diaphane.TransferFunction.default(vol.value_range)))
        rec = d.records
        d.close()
        return brick, rec, stats

    out = run_threads(2, body)
    recs = out[0][1]
    assert [r["frame"] for r in recs] == [0, 1, 2]
    assert [(r["built_macrocells"], r["classified"]) for r in recs] == [(True, True), (False, False), (False, True)]


def test_sort_last_frames_in_flight_give_the_same_images(vol):
    scenes = scenes_for(vol, 6)
    one, _ = run_mode("sort-last", 3, vol, scenes, in_flight=1, balance="static")
    two, _ = run_mode("sort-last", 3, vol, scenes, in_flight=2, balance="static")
    assert len(one) == len(two) == 6
    for a, b in zip(one, two):
        assert np.array_equal(a.rgba, b.rgba)


class Live(Source):
    """A viewer-like source: the display rank's scenes appear one at a time,
    with 'nothing new' answers in between."""

    def __init__(self, scenes):
        self.todo = list(scenes)
        self.calls = 0

    def next(self):
        self.calls += 1
        if self.calls % 3:
            return None
        if not self.todo:
            return STOP
        return self.todo.pop(0)

    def tag(self, scene):
        return ("tag", self.calls)


@pytest.mark.parametrize("mode, n, options", [("single", 1, {}), ("sort-last", 3, {"in_flight": 2}),
                                              ("sort-first", 3, {})])
def test_follow_renders_a_live_source_known_only_to_the_display_rank(vol, mode, n, options):
    scenes = scenes_for(vol, 3)

    def body(comm):
        got = []
        with open_driver(comm, vol, mode, **options) as d:
            d.follow(Live(scenes) if comm.rank == 0 else None, got.append if comm.rank == 0 else None)
        return got

    frames = run_threads(n, body)[0] if n > 1 else body(SelfComm())
    assert [f.id for f in frames] == [0, 1, 2]
    assert all(f.tag[0] == "tag" for f in frames)
    for s, f in zip(scenes, frames):
        assert np.abs(f.image.rgba - diaphane.render(vol, scene=s).rgba).max() <= 1e-5


def test_telemetry_has_one_line_per_frame_and_rank(vol, tmp_path):
    scenes = scenes_for(vol, 3)
    path = tmp_path / "t.jsonl"

    def body(comm):
        tel = JsonlWriter(path) if comm.rank == 0 else None
        with open_driver(comm, vol, "sort-last", telemetry=tel) as d:
            d.frames(scenes[:2])
            d.frames(scenes[2:])
        if tel is not None:
            tel.close()

    run_threads(3, body)
    lines = read_jsonl(path)
    assert len(lines) == 3 * 3
    for line in lines:
        assert set(FIELDS) <= set(line) and isinstance(line["rank"], int)
        assert line["mode"] == "sort-last" and line["ranks"] == 3 and len(line["brick"]) == 3
    assert sorted({line["frame"] for line in lines}) == [0, 1, 2], "ids run on across calls"
    with pytest.raises(diaphane.SceneError, match=r"\.jsonl"):
        JsonlWriter(tmp_path / "t.json")


def run_cli(*args, cwd=None):
    r = subprocess.run([sys.executable, "-m", "diaphane", *map(str, args)], capture_output=True, text=True,
                       cwd=cwd, timeout=300)
    return r.returncode, r.stdout, r.stderr


def test_animate_takes_a_scene_file_and_a_camera_path(tmp_path):
    """The scene's camera, transfer function and settings; its time step is where the animation starts."""
    n, steps = 24, 5
    arr = diaphane.datasets.time_varying_array(n, steps)
    s = 2.0 / (n - 1)
    vol0 = diaphane.Volume(arr[0], (s, s, s), (-1, -1, -1))
    tf = diaphane.TransferFunction.preset("magma", (float(arr.min()), float(arr.max())), "ramp", 0.4)
    scene = diaphane.Scene(diaphane.Camera.fit(vol0, 60, 10), tf, 40, 32, method="mip", time_step=2)
    scene.save(tmp_path / "s.json")
    out = tmp_path / "frames"
    rc, so, se = run_cli("animate", "--demo", "time-varying", "--demo-size", n, "--demo-steps", steps, "-o", out,
                         "--scene", tmp_path / "s.json", "--telemetry", tmp_path / "a.jsonl", "-q")
    assert rc == 0, se
    assert sorted(os.listdir(out)) == [f"frame_{t:05d}.png" for t in (2, 3, 4)]
    ref = diaphane.render(diaphane.Volume(arr[2], (s, s, s), (-1, -1, -1)), scene=scene)
    # the frame's PNG is joined from bands deflated where they were rendered: compare its pixels
    assert np.array_equal(_native.decode_png((out / "frame_00002.png").read_bytes()), ref.to_uint8(scene.background))
    assert {line["time_step"] for line in read_jsonl(tmp_path / "a.jsonl")} == {2, 3, 4}
    rc, so, se = run_cli("animate", "--demo", "time-varying", "--demo-size", n, "--demo-steps", steps, "-o",
                         tmp_path / "zoom", "--camera-path", "zoom-in", "-q")
    assert rc == 0, se
    a, b = ((tmp_path / "zoom" / f"frame_{t:05d}.png").read_bytes() for t in (0, 4))
    assert a != b, "the camera moves along the path"
    rc, so, se = run_cli("animate", "--demo", "time-varying", "-o", tmp_path / "x", "--camera-path", "spiral")
    assert rc == 2 and "unknown camera path 'spiral'" in se and "Traceback" not in se


def test_render_and_bench_write_telemetry(tmp_path):
    rc, so, se = run_cli("render", "--demo", "marschner-lobb", "--demo-size", 32, "--size", "40x30", "-o",
                         tmp_path / "a.png", "--parallel", "sort-last", "--ranks", 3, "--telemetry",
                         tmp_path / "r.jsonl", "-q")
    assert rc == 0, se
    lines = read_jsonl(tmp_path / "r.jsonl")
    assert sorted(line["rank"] for line in lines) == [0, 1, 2]
    rc, so, se = run_cli("render", "--demo", "marschner-lobb", "-o", tmp_path / "b.png", "--telemetry",
                         tmp_path / "no-such-folder" / "r.jsonl")
    assert rc == 2 and "does not exist" in se
    assert not (tmp_path / "b.png").exists()
    json.dumps(lines)

"""Clip planes through every driver: single, sort-last and sort-first at N = 3
and processor groups over a time series give the pixels of one process
(threads here; the same under a real ``mpiexec -n 3`` through the CLI)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

import diaphane
from diaphane.drivers import open_driver
from diaphane.io.series import ArraySeries
from diaphane.transport import SelfComm, run_threads

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from conftest import MPIEXEC, mpi_missing  # noqa: E402

W, H = 48, 40


def planes_for(vol):
    """Two oblique planes through the volume, neither along a brick face."""
    c = vol.center
    return [(c, (0.8, -0.3, 0.4)), ((c[0], c[1] + 0.1, c[2] - 0.2), (-0.1, 0.2, -1.0))]


def run_mode(mode, n, source, scenes, **options):
    def body(comm):
        with open_driver(comm, source, mode, **options) as d:
            return d.frames(scenes)
    return run_threads(n, body)[0] if n > 1 else body(SelfComm())


@pytest.mark.parametrize("mode, n", [("single", 1), ("sort-last", 3), ("sort-first", 3)])
def test_every_mode_clips_as_one_process(mode, n):
    vol = diaphane.datasets.marschner_lobb(36)
    tf = diaphane.TransferFunction.preset("viridis", vol.value_range, "bands", 0.5)
    cam = diaphane.Camera.fit(vol, 20, 25)
    planes = planes_for(vol)
    # the planes change between frames: a driver must not keep the last frame's
    scenes = [diaphane.Scene(cam.orbit(50 * i, 0), tf, W, H, early_termination=None, clip_planes=planes[: i % 3],
                             shading=i == 2) for i in range(4)]
    images = run_mode(mode, n, vol, scenes)
    for s, img in zip(scenes, images):
        ref = diaphane.render(vol, scene=s)
        assert np.abs(img.rgba - ref.rgba).max() <= 1e-5, (mode, n, len(s.clip_planes))
    assert np.abs(images[1].rgba - diaphane.render(vol, scene=scenes[1].replace(clip_planes=())).rgba).max() > 0.1


@pytest.mark.parametrize("inner", ["sort-last", "sort-first"])
def test_groups_clip_each_step_of_a_series(inner):
    arr = diaphane.datasets.time_varying_array(24, 5)
    ser = ArraySeries(arr)
    tf = diaphane.TransferFunction.preset("inferno", ser.value_range(), "ramp", 0.4)
    vol0 = diaphane.Volume(arr[0])
    cam = diaphane.Camera.fit(vol0)
    planes = planes_for(vol0)
    scenes = [diaphane.Scene(cam, tf, W, H, early_termination=None, time_step=t, clip_planes=planes)
              for t in (3, 0, 4, 1)]
    images = run_mode("groups", 4, ser, scenes, groups=2, inner=inner)
    for s, img in zip(scenes, images):
        step = diaphane.Volume(arr[s.time_step])
        ref = diaphane.render(step, scene=s)
        assert np.abs(img.rgba - ref.rgba).max() <= 1e-5, (inner, s.time_step)
        assert np.abs(ref.rgba - diaphane.render(step, scene=s.replace(clip_planes=())).rgba).max() > 0.05


CLIP = ["--clip", "0.1,0,0,1,0.3,-0.2", "--clip", "0,0,-0.2,0.1,-0.2,1"]


def _cli(args, n=None, timeout=300):
    cmd = [sys.executable, "-m", "diaphane", *map(str, args)]
    if n is not None:
        exe = MPIEXEC if os.path.exists(MPIEXEC) else shutil.which("mpiexec")
        cmd = [exe, "-n", str(n), *cmd]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                       env=dict(os.environ, RAYON_NUM_THREADS="1"))
    assert r.returncode == 0, r.stderr[-2000:]


def _pixels(path):
    from test_mpi import _png_pixels
    return _png_pixels(path).astype(np.int16)


@pytest.mark.mpi
@pytest.mark.skipif(mpi_missing() is not None, reason=str(mpi_missing()))
def test_clip_planes_under_mpiexec_equal_one_process(tmp_path):
    base = ["render", "--demo", "marschner-lobb", "--demo-size", 32, "--size", "56x44", "--early-termination", "off",
            *CLIP]
    _cli([*base, "-o", tmp_path / "one.png"])
    _cli([*base[:-len(CLIP)], "-o", tmp_path / "unclipped.png"])
    one = _pixels(tmp_path / "one.png")
    assert np.abs(one - _pixels(tmp_path / "unclipped.png")).max() > 30, "the planes must show"
    for parallel in ("sort-last", "sort-first"):
        out = tmp_path / f"{parallel}.png"
        _cli([*base, "--parallel", parallel, "-o", out], n=3)
        assert np.abs(_pixels(out) - one).max() <= 1, parallel
    # a series: processor groups of the animate command
    anim = ["animate", "--demo", "time-varying", "--demo-size", 20, "--demo-steps", 4, "--size", "40x32", *CLIP]
    _cli([*anim, "-o", tmp_path / "anim1"])
    _cli([*anim, "--groups", "auto", "--parallel", "sort-last", "-o", tmp_path / "anim3"], n=3)
    for t in range(4):
        name = f"frame_{t:05d}.png"
        assert (tmp_path / "anim3" / name).read_bytes() == (tmp_path / "anim1" / name).read_bytes(), t


def test_out_of_core_bricks_clip_as_in_core(tmp_path):
    """Bricks read within a memory budget (render/bricked.py) trim by the same planes."""
    pytest.importorskip("zarr", reason="pip install zarr for the out-of-core bricks")
    from conftest import smooth_field
    from test_outofcore import write_zarr
    from diaphane.io import open_source
    store = write_zarr(str(tmp_path / "f.zarr"), smooth_field((50, 44, 38), seed=2, dtype=np.uint16))
    vol = open_source(store).volume(0)
    tf = diaphane.TransferFunction.preset("viridis", vol.value_range, "ramp", 0.3)
    scene = diaphane.Scene(diaphane.Camera.fit(vol, 40, 25), tf, 64, 56, early_termination=None,
                           clip_planes=planes_for(vol))
    ref = diaphane.render(vol, scene=scene)
    assert np.abs(ref.rgba - diaphane.render(vol, scene=scene.replace(clip_planes=())).rgba).max() > 0.05
    img = diaphane.render(open_source(store), scene=scene, memory_budget=200_000)
    assert img.stats["brick_reads"] > 1
    assert np.abs(img.rgba - ref.rgba).max() <= 2e-5

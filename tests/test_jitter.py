"""Jittered ray starts (DESIGN §6): the lattice of every ray is shifted by the
lowbias32 hash of its full-image pixel, so wood-grain rings become noise while
a split volume (sort-last, sort-first, in process and under mpiexec) still
renders the image of the whole; the setting travels through Scene files and
the CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import diaphane
from diaphane.composite import STRATEGIES
from diaphane.drivers import sortfirst as sf
from diaphane.parallel.comm import run_threads
from diaphane.parallel.sortlast import SortLastRenderer

import test_sortfirst
from conftest import mpi_missing
from test_mpi import mpirun
from test_sortlast import cameras, make_volume, tf_for

HERE = os.path.dirname(os.path.abspath(__file__))


def shells(n=64):
    """Distance from the centre of an n^3 grid, in voxels."""
    c = (n - 1) / 2
    z, y, x = np.meshgrid(*(np.arange(n, dtype=np.float64) - c,) * 3, indexing="ij")
    return diaphane.Volume(np.sqrt(x * x + y * y + z * z).astype(np.float32))


def ring_energy(img, ref, centre):
    """Energy of the rings in the error: the error averaged over one-pixel
    annuli about ``centre`` (what is the same all around a ring), high-passed
    along the radius (minus its 5-pixel moving mean), squared and summed."""
    err = (img.rgba[..., :3] - ref.rgba[..., :3]).mean(axis=2)
    h, w = err.shape
    y, x = np.mgrid[0:h, 0:w]
    r = np.hypot(x + 0.5 - centre[0], y + 0.5 - centre[1]).astype(int)
    count = np.bincount(r.ravel())
    mean = np.bincount(r.ravel(), err.ravel()) / np.maximum(count, 1)
    mean = mean[count > 8]
    high = mean - np.convolve(mean, np.ones(5) / 5, mode="same")
    return float((high[3:-3] ** 2).sum())


def test_jitter_turns_rings_into_noise():
    """Orthographic view of concentric shells (opaque bands of the distance
    field): with a step of one voxel the lattice phase at each shell depends on
    the radius alone, so the error against a fine render is a ring pattern;
    jitter spreads it over pixels, and the ring-coherent part drops."""
    vol = shells()
    tf = diaphane.TransferFunction(
        colors=[(0, 1, 1, 1), (40, 1, 1, 1)],
        opacities=[(0, 0), (9, 0), (10, 0.6), (11, 0), (19, 0), (20, 0.6), (21, 0), (40, 0)], domain=(0, 40))
    c = vol.center
    cam = diaphane.Camera((c[0], c[1], c[2] + 100), c, (0, 1, 0), projection="orthographic", view_height=66)
    size = 128
    kw = dict(step=1.0, early_termination=None)
    ref = diaphane.render(vol, cam, tf, size, size, step=0.05, early_termination=None)
    plain = diaphane.render(vol, cam, tf, size, size, **kw)
    jittered = diaphane.render(vol, cam, tf, size, size, jitter=True, **kw)
    centre = (size / 2, size / 2)
    e_plain, e_jit = ring_energy(plain, ref, centre), ring_energy(jittered, ref, centre)
    assert e_plain > 1e-3, e_plain  # the rings are there without jitter (2.8e-3 when written)
    assert e_jit < 0.1 * e_plain, (e_jit, e_plain)  # 0.007 of it when written
    # the noise is unbiased: the mean over the image stays as close to the reference
    assert abs(float(jittered.rgba.mean() - ref.rgba.mean())) <= abs(float(plain.rgba.mean() - ref.rgba.mean())) + 2e-3


def test_jitter_depends_on_the_full_image_pixel():
    """A rectangle of the image renders the same pixels as the whole frame."""
    vol = make_volume()
    tf = tf_for(vol)
    cam = cameras(vol)["front"]
    full = diaphane.render(vol, cam, tf, 37, 29, jitter=True)
    plain = diaphane.render(vol, cam, tf, 37, 29)
    assert not np.array_equal(full.rgba, plain.rgba)
    part = diaphane.render_partial(vol, cam, tf, 37, 29, rect=(5, 7, 30, 20), jitter=True)
    assert np.array_equal(part.rgba, full.rgba[7:20, 5:30])


@pytest.mark.parametrize("strategy", list(STRATEGIES))
def test_sort_last_equals_serial_with_jitter(strategy):
    vol = make_volume()
    tf = tf_for(vol)
    cams = cameras(vol)
    refs = {cn: diaphane.render(vol, cam, tf, 37, 29, jitter=True, shading=True, early_termination=None)
            for cn, cam in cams.items()}

    def body(comm):
        r = SortLastRenderer(comm, vol)
        return {cn: r.render(cam, tf, 37, 29, strategy=strategy, jitter=True, shading=True, early_termination=None)
                for cn, cam in cams.items()}

    for cn, img in run_threads(3, body)[0].items():
        assert np.abs(img.rgba - refs[cn].rgba).max() <= 1e-5, (strategy, cn)


@pytest.mark.parametrize("mode", sf.MODES)
def test_sort_first_equals_serial_with_jitter(mode):
    vol, tf, cams = test_sortfirst.scene()
    jobs = [diaphane.Scene(c, tf, 61, 47, jitter=True) for c in cams]
    imgs = run_threads(3, sf.render_sort_first, vol, jobs, mode=mode, tile=(16, 12))[0]
    for img, j in zip(imgs, jobs):
        assert np.array_equal(img.rgba, diaphane.render(vol, j.camera, tf, 61, 47, jitter=True).rgba)


@pytest.mark.mpi
@pytest.mark.skipif(mpi_missing() is not None, reason=str(mpi_missing()))
@pytest.mark.parametrize("mode", ["sort-last", "sort-first"])
def test_parallel_equals_serial_with_jitter_under_mpiexec(mode):
    rc, out, err, _ = mpirun(3, os.path.join(HERE, "mpi", "quality_check.py"), mode, "--jitter")
    assert rc == 0, out[-2000:] + err[-2000:]
    lines = [l for l in out.splitlines() if "N=3" in l]
    expect = len(STRATEGIES) * len(cameras(make_volume())) if mode == "sort-last" else len(sf.SCHEMES) * len(sf.MODES)
    assert len(lines) == expect and all(l.endswith("ok") for l in lines), out[-2000:]


def test_scene_round_trip_and_cli(tmp_path):
    vol = make_volume()
    scene = diaphane.Scene(cameras(vol)["front"], tf_for(vol), 37, 29, jitter=True)
    path = scene.save(tmp_path / "s.json")
    with open(path) as fh:
        assert json.load(fh)["settings"]["jitter"] is True
    back = diaphane.Scene.load(path)
    assert back.jitter is True and back.key() == scene.key()
    assert diaphane.Scene.load(diaphane.Scene(scene.camera, scene.transfer_function, 37, 29).save(
        tmp_path / "t.json")).jitter is False
    with pytest.raises(diaphane.SceneError, match="jitter"):
        diaphane.Scene(scene.camera, scene.transfer_function, 37, 29, jitter="yes")
    bad = dict(scene.to_dict())
    bad["settings"] = dict(bad["settings"], jitter=1)
    with pytest.raises(diaphane.SceneError, match="jitter"):
        diaphane.Scene.from_dict(bad)
    # the CLI flag: saved with the scene, and the scene renders the same bytes again
    np.save(tmp_path / "v.npy", vol.array)
    saved, a, b, c = tmp_path / "cli.json", tmp_path / "a.png", tmp_path / "b.png", tmp_path / "c.png"
    cli = [sys.executable, "-m", "diaphane", "render", str(tmp_path / "v.npy"), "--size", "40x30", "--step", "2"]
    for extra in ([str(a), "--jitter", "--save-scene", str(saved)], [str(b), "--scene", str(saved)], [str(c)]):
        r = subprocess.run(cli + ["-o"] + extra, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
    assert json.loads(saved.read_text())["settings"]["jitter"] is True
    assert a.read_bytes() == b.read_bytes() != c.read_bytes()

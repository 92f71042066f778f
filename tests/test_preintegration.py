"""Pre-integrated segments (DESIGN §6): a segment belongs to the renderer of its
front sample and reads its back sample from ghost layers (⌈step⌉ + 1 planes),
so split volumes (sort-last at N = 3 with every strategy, in process and under
mpiexec; sort-first) render the image of the whole; skipping changes nothing;
a step of one voxel beats plain sampling at half a voxel against the
continuous model, on a smooth field and on thin plates (segments cut into
pieces where the field bends); other methods and gpu-slices refuse it."""

from __future__ import annotations

import os

import numpy as np
import pytest

import diaphane
from diaphane.composite import STRATEGIES
from diaphane.drivers import sortfirst as sf
from diaphane.model.volume import Brick, grow_box
from diaphane.parallel.comm import run_threads
from diaphane.parallel.sortlast import SortLastRenderer

import test_sortfirst
from conftest import mpi_missing
from test_mpi import mpirun
from test_sortlast import cameras, make_volume, tf_for

HERE = os.path.dirname(os.path.abspath(__file__))

SCENE_A_TF = dict(colors=[(0.0, 0.23, 0.30, 0.75), (0.5, 0.87, 0.87, 0.87), (1.0, 0.71, 0.02, 0.15)],
                  opacities=[(0.0, 0.0), (0.40, 0.0), (0.50, 0.20), (0.60, 0.0), (0.85, 0.0), (1.0, 0.05)],
                  domain=(0, 1))


def psnr(img, ref):
    a, b = (np.asarray(x.to_uint8((0, 0, 0)), np.float64) for x in (img, ref))
    return float(10 * np.log10(255.0 ** 2 / np.mean((a - b) ** 2)))


def banded(vol):
    """Opacity in two bands only, so whole macrocells are transparent and skipped."""
    lo, hi = vol.value_range
    w = hi - lo
    return diaphane.TransferFunction(
        colors=[(lo, 0.1, 0.3, 0.9), (hi, 0.9, 0.5, 0.1)],
        opacities=[(lo, 0), (lo + 0.3 * w, 0), (lo + 0.35 * w, 0.6), (lo + 0.4 * w, 0), (lo + 0.7 * w, 0),
                   (lo + 0.75 * w, 0.4), (lo + 0.8 * w, 0)], domain=(lo, hi))


def test_skipping_changes_nothing_and_the_segments_differ_from_samples():
    vol = make_volume()
    tf = banded(vol)
    for cn, cam in cameras(vol).items():
        for shading in (False, True):
            kw = dict(preintegrated=True, shading=shading, early_termination=None, step=0.8)
            a = diaphane.render(vol, cam, tf, 37, 29, **kw)
            b = diaphane.render(vol, cam, tf, 37, 29, skipping=False, **kw)
            assert np.array_equal(a.rgba, b.rgba), (cn, shading)
    plain = diaphane.render(vol, cam, tf, 37, 29, early_termination=None, step=0.8)
    assert np.abs(plain.rgba - a.rgba).max() > 1e-3


@pytest.mark.parametrize("step", [0.5, 1.0, 2.5])
@pytest.mark.parametrize("strategy", list(STRATEGIES))
def test_sort_last_equals_serial(strategy, step):
    vol = make_volume()
    tf = banded(vol)
    cams = cameras(vol)
    kw = dict(preintegrated=True, shading=True, early_termination=None, step=step, jitter=step == 1.0)
    refs = {cn: diaphane.render(vol, cam, tf, 37, 29, **kw) for cn, cam in cams.items()}

    def body(comm):
        r = SortLastRenderer(comm, vol)
        return {cn: r.render(cam, tf, 37, 29, strategy=strategy, **kw) for cn, cam in cams.items()}

    for cn, img in run_threads(3, body)[0].items():
        assert np.abs(img.rgba - refs[cn].rgba).max() <= 1e-5, (strategy, step, cn)


def test_sort_first_equals_serial():
    vol, tf, cams = test_sortfirst.scene()
    jobs = [diaphane.Scene(c, tf, 61, 47, preintegrated=True, step=1.0) for c in cams]
    imgs = run_threads(3, sf.render_sort_first, vol, jobs, tile=(16, 12))[0]
    for img, j in zip(imgs, jobs):
        assert np.array_equal(img.rgba, diaphane.render(vol, j.camera, tf, 61, 47, preintegrated=True, step=1.0).rgba)


@pytest.mark.mpi
@pytest.mark.skipif(mpi_missing() is not None, reason=str(mpi_missing()))
@pytest.mark.parametrize("mode", ["sort-last", "sort-first"])
def test_parallel_equals_serial_under_mpiexec(mode):
    rc, out, err, _ = mpirun(3, os.path.join(HERE, "mpi", "quality_check.py"), mode, "--preintegrated", "--jitter")
    assert rc == 0, out[-2000:] + err[-2000:]
    lines = [l for l in out.splitlines() if "N=3" in l]
    assert lines and all(l.endswith("ok") for l in lines), out[-2000:]


def test_ghosts_follow_the_step():
    dims = (40, 30, 20)
    owned = ((10, 20), (0, 15), (5, 20))
    assert grow_box(owned, dims, True) == ((9, 22), (0, 17), (4, 20))
    assert grow_box(owned, dims, True, preintegrate_step=1.0) == ((8, 22), (0, 17), (3, 20))
    assert grow_box(owned, dims, False, preintegrate_step=2.5) == ((6, 24), (0, 19), (1, 20))
    vol = make_volume()
    brick = Brick.of(vol, ((4, 9), (3, 10), (2, 8)), shading=True)
    cam = cameras(vol)["front"]
    with pytest.raises(diaphane.DiaphaneError, match="pre-integrated at step 2"):
        diaphane.render_partial(brick, cam, tf_for(vol), 37, 29, preintegrated=True, step=2.0)


def test_a_voxel_step_beats_plain_half_voxel_steps_on_a_smooth_field():
    """Against the continuous model (plain sampling at 0.02 voxels) on a
    quadratic field, where values along a ray are smooth between samples."""
    n = 48
    z, y, x = np.meshgrid(*(np.arange(n, dtype=np.float64),) * 3, indexing="ij")
    vol = diaphane.Volume((((x - 20) ** 2 + (y - 24) ** 2 + (z - 22) ** 2) / 1500.0).astype(np.float32))
    tf = diaphane.TransferFunction(**SCENE_A_TF)
    cam = diaphane.Camera.fit(vol, 30, 25)
    ref = diaphane.render(vol, cam, tf, 96, 96, step=0.02, early_termination=None)
    half = psnr(diaphane.render(vol, cam, tf, 96, 96, step=0.5, early_termination=None), ref)
    pre = psnr(diaphane.render(vol, cam, tf, 96, 96, step=1.0, preintegrated=True, early_termination=None), ref)
    assert pre >= half + 3, (pre, half)  # 61.9 against 48.2 dB when written


def thin_plates(n=40):
    """CT-like: air (-1000) with one-voxel plates of bone (500) along an axis and
    a skew plane, and a shell of 300: between two samples a step apart the
    trilinear field rises to a peak the chord of the two values cuts off."""
    z, y, x = np.meshgrid(*(np.arange(n, dtype=np.float64),) * 3, indexing="ij")
    a = np.full((n, n, n), -1000.0)
    a[:, :, 12] = 500.0
    a[np.abs(x + 0.7 * y - 0.4 * z - 30) < 0.5] = 500.0
    a[np.abs(np.sqrt((x - 24) ** 2 + (y - 20) ** 2 + (z - 21) ** 2) - 11) < 0.6] = 300.0
    tf = diaphane.TransferFunction(colors=[(-1000, 0.2, 0.2, 0.2), (0, 0.9, 0.6, 0.5), (500, 1, 1, 1)],
                                   opacities=[(-1000, 0), (-200, 0), (500, 0.6)], domain=(-1000, 500))
    return diaphane.Volume(a.astype(np.float32)), tf


def test_a_voxel_step_follows_thin_plates_between_its_samples():
    """Where the field bends away from the chord (the tangents at a segment's
    ends), the segment is cut into pieces with the field sampled between them:
    against the continuous model, a step of one voxel then beats plain
    sampling at half a voxel on sharp, CT-like data too (44.6 / 44.0 dB
    against 38.9 / 35.9 when written; the chord alone gave 24.8 / 21.0)."""
    vol, tf = thin_plates()
    for az, el in ((30, 25), (75, -40)):
        cam = diaphane.Camera.fit(vol, az, el)
        ref = diaphane.render(vol, cam, tf, 96, 96, step=0.02, early_termination=None)
        half = psnr(diaphane.render(vol, cam, tf, 96, 96, step=0.5, early_termination=None), ref)
        pre = psnr(diaphane.render(vol, cam, tf, 96, 96, step=1.0, preintegrated=True, early_termination=None), ref)
        assert pre >= half + 3, (az, el, pre, half)


def test_refused_where_it_does_not_apply(tmp_path):
    vol = make_volume()
    cam, tf = cameras(vol)["front"], tf_for(vol)
    with pytest.raises(diaphane.SceneError, match="preintegrated.*composite"):
        diaphane.render(vol, cam, tf, 37, 29, method="mip", preintegrated=True)
    # the GPU ray caster pre-integrates (tests/test_gpu.py); its slicer does not
    with pytest.raises(diaphane.SceneError, match="preintegrated=True is not supported by the gpu-slices"):
        diaphane.render(vol, cam, tf, 37, 29, preintegrated=True, renderer="gpu-slices")
    scene = diaphane.Scene(cam, tf, 37, 29, preintegrated=True)
    back = diaphane.Scene.load(scene.save(tmp_path / "s.json"))
    assert back.preintegrated is True and back.key() == scene.key()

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
from conftest import mpi_missing, smooth_field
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
    # a volume of several macrocells a side, where skipping passes over much
    big = diaphane.Volume(smooth_field((40, 36, 30), seed=2), spacing=(1, 1, 1.5))
    tf, cam = banded(big), diaphane.Camera.fit(big, 25, 15)
    for shading in (False, True):
        kw = dict(preintegrated=True, shading=shading, early_termination=None, step=1.0)
        a = diaphane.render(big, cam, tf, 48, 40, **kw)
        b = diaphane.render(big, cam, tf, 48, 40, skipping=False, **kw)
        assert np.array_equal(a.rgba, b.rgba), shading
        assert a.rgba[..., 3].max() > 0.2
        assert a.stats["samples"] < 0.95 * b.stats["samples"], "skipping must skip something here"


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


def kept_length(step, plane_z, keep_above, z_start=45.5, z_lo=0.0, z_hi=11.0):
    """The ray length a pre-integrated render keeps along a ray travelling -z
    from z_start through the domain [z_lo, z_hi] with one clip plane z = plane_z
    (DESIGN §6: a segment is kept when its front sample is): the lattice points
    z_start - k step in the domain each own the segment to the next point (cut
    at the domain's exit), and the first one also owns the piece from the
    domain's entry to it."""
    pts = [z_start - k * step for k in range(int((z_start - z_lo) / step) + 2)]
    pts = [z for z in pts if z_lo <= z <= z_hi]
    kept = (lambda z: z >= plane_z) if keep_above else (lambda z: z <= plane_z)
    total = 0.0
    for i, z in enumerate(pts):
        if kept(z):
            total += z - max(z - step, z_lo) + (z_hi - z if i == 0 else 0.0)
    return total


@pytest.mark.parametrize("step", [0.5, 1.0])
def test_a_clip_plane_keeps_a_segment_with_its_front_sample(step):
    # a constant field: every segment is its point sample's opacity over its
    # length, so the alpha of a ray says how much of it was kept
    n, a = 12, 0.3
    vol = diaphane.Volume(np.full((n, n, n), 0.5, np.float32))
    c = vol.center
    tf = diaphane.TransferFunction(colors=[(0, 1, 1, 1), (1, 1, 1, 1)], opacities=[(0, a), (1, a)], domain=(0, 1))
    cam = diaphane.Camera((c[0], c[1], c[2] + 40), c, (0, 1, 0), projection="orthographic", view_height=8.0)
    kw = dict(step=step, preintegrated=True, early_termination=None)
    for plane_z, above in ((4.37, True), (6.81, True), (6.81, False), (4.0, False)):
        normal = (0, 0, 1) if above else (0, 0, -1)
        planes = [((0, 0, plane_z), normal)]
        img = diaphane.render(vol, cam, tf, 8, 8, clip_planes=planes, **kw)
        alpha = img.rgba[..., 3]
        assert np.ptp(alpha) <= 1e-6, "every ray crosses the same lattice"
        length = np.log1p(-float(alpha[4, 4])) / np.log1p(-a)
        want = kept_length(step, plane_z, above)
        assert abs(length - want) <= 1e-4, (plane_z, above, length, want)
        # (the scenes tell the rule from cutting segments at the plane)
        assert abs(want - ((n - 1) - plane_z if above else plane_z)) >= 0.1 or plane_z == 4.0
        # the crop box of the same half-space is the same six-plane rule
        lo, hi = ((-1, -1, plane_z), (n, n, n)) if above else ((-1, -1, -1), (n, n, plane_z))
        cropped = diaphane.render(vol, cam, tf, 8, 8, crop=(lo, hi), **kw)
        assert np.array_equal(cropped.rgba, img.rgba), (plane_z, above)
    whole = diaphane.render(vol, cam, tf, 8, 8, **kw)
    assert abs(np.log1p(-float(whole.rgba[4, 4, 3])) / np.log1p(-a) - (n - 1)) <= 1e-4


def test_sort_last_with_clip_planes_equals_serial():
    vol = make_volume()
    tf = banded(vol)
    c = vol.center
    planes = [((c[0] + 0.13, c[1], c[2]), (-1.0, 0.2, 0.1)), ((c[0], c[1] - 0.21, c[2]), (0.1, 1.0, -0.3))]
    kw = dict(preintegrated=True, shading=True, early_termination=None, step=1.0, clip_planes=planes)
    cams = cameras(vol)
    refs = {cn: diaphane.render(vol, cam, tf, 37, 29, **kw) for cn, cam in cams.items()}
    unclipped = diaphane.render(vol, cams["front"], tf, 37, 29, **{**kw, "clip_planes": None})
    assert np.abs(unclipped.rgba - refs["front"].rgba).max() > 0.05, "the planes must cut something visible"

    def body(comm):
        r = SortLastRenderer(comm, vol)
        return {cn: r.render(cam, tf, 37, 29, **kw) for cn, cam in cams.items()}

    for cn, img in run_threads(3, body)[0].items():
        assert np.abs(img.rgba - refs[cn].rgba).max() <= 1e-5, cn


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

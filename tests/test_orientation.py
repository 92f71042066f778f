"""Oriented volumes (DESIGN §6): flips, permutations and rotations from the
header render the same world as the data stored unrotated, without copying
the array; parallel == serial holds with a rotated volume.

Tolerance 1/255: the two renders sample the same world points, but through
differently rounded ray frames (and the stored data are the same numbers in
another order), so only float rounding differs; at 8 bits that is invisible.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import diaphane
from diaphane.errors import DataError, SceneError
from diaphane.io import open_volume
from diaphane.model.orientation import describe
from diaphane.parallel.comm import run_threads
from diaphane.parallel.sortlast import SortLastRenderer

from conftest import save_comparison, smooth_field
from io_helpers import write_dicom_series, write_nifti, write_nrrd

W, H = 48, 40
TOL = 1.0 / 255
SPACING = (0.9, 1.1, 1.3)
ORIGIN = (-4.0, 2.0, 5.0)


def world():
    """The reference: world data stored unrotated (identity direction)."""
    return diaphane.Volume(smooth_field((11, 13, 15), seed=3), SPACING, ORIGIN)


def tf_for(lo, hi):
    w = hi - lo
    return diaphane.TransferFunction(
        colors=[(lo, 0.1, 0.3, 0.9), (lo + 0.5 * w, 0.9, 0.9, 0.2), (hi, 0.9, 0.1, 0.1)],
        opacities=[(lo, 0.0), (lo + 0.4 * w, 0.1), (hi, 0.4)], domain=(lo, hi))


def cameras(vol):
    c = np.array(vol.center)
    d = vol.diagonal
    out = [diaphane.Camera(tuple(c + 1.8 * d * np.array(v) / np.linalg.norm(v)), tuple(c), (0, 0, 1), fov=35.0)
           for v in ((0.3, -1, 0.4), (-1, 0.2, -0.3))]
    out.append(diaphane.Camera(tuple(c + d * np.array([0.5, -0.6, 0.4])), tuple(c), (0, 0, 1),
                               projection="orthographic", view_height=1.2 * d))
    return out


def same_images(a, b, tf, artifacts, name, cams, **kw):
    for i, cam in enumerate(cams):
        ia = diaphane.render(a, cam, tf, W, H, early_termination=None, **kw)
        ib = diaphane.render(b, cam, tf, W, H, early_termination=None, **kw)
        assert ia.rgba[..., 3].max() > 0.2, "the view must see the volume"
        err = float(np.abs(ia.rgba - ib.rgba).max())
        if err > TOL:
            folder = save_comparison(artifacts, f"{name}-{i}", ia.rgba, ib.rgba)
            raise AssertionError(f"{name} camera {i}: max difference {err:.3g} (images in {folder})")


def test_volume_direction_and_index_to_world():
    a = smooth_field((6, 5, 4), seed=1)          # dims (x, y, z); the array is [z, y, x]
    flip = ((-1, 0, 0), (0, 1, 0), (0, 0, 1))
    vol = diaphane.Volume(a, (2, 3, 4), (10, 20, 30), flip)
    assert vol.array is a                                  # used as it is, never a flipped copy
    m = vol.index_to_world
    np.testing.assert_allclose(m @ [5, 4, 3, 1], [10 - 10, 20 + 12, 30 + 12, 1])
    assert vol.bounds == ((0.0, 20.0, 30.0), (10.0, 32.0, 42.0))
    assert vol.diagonal == pytest.approx(math.hypot(10, 12, 12))
    assert describe(vol.direction) == "LAS (x flipped)"
    assert describe(None) == "RAS"
    with pytest.raises(DataError, match="not perpendicular"):
        diaphane.Volume(a, direction=((1, 0.2, 0), (0, 1, 0), (0, 0, 1)))
    with pytest.raises(DataError, match="unit vectors"):
        diaphane.Volume(a, direction=((2, 0, 0), (0, 1, 0), (0, 0, 1)))


@pytest.mark.parametrize("method", ["composite", "mip"])
def test_nifti_flipped_x_renders_the_world_unflipped(tmp_path, artifacts, method):
    pytest.importorskip("nibabel")
    ref = world()
    nx = ref.dims[0]
    affine = np.diag([-SPACING[0], SPACING[1], SPACING[2], 1.0])
    affine[:3, 3] = (ORIGIN[0] + (nx - 1) * SPACING[0], ORIGIN[1], ORIGIN[2])
    path = write_nifti(tmp_path / "flip.nii", np.ascontiguousarray(ref.array[:, :, ::-1]), affine=affine)
    vol = open_volume(path)
    assert describe(vol.direction) == "LAS (x flipped)"
    np.testing.assert_allclose(vol.bounds, ref.bounds, atol=1e-5)
    lo, hi = ref.value_range
    same_images(vol, ref, tf_for(lo, hi), artifacts, f"nifti-flip-{method}", cameras(ref), method=method)
    # a world-space crop of a flipped volume is still exact
    crop = ((ORIGIN[0] + 2, ORIGIN[1] + 1, ORIGIN[2] + 2), (ORIGIN[0] + 9, ORIGIN[1] + 11, ORIGIN[2] + 10))
    same_images(vol, ref, tf_for(lo, hi), artifacts, "nifti-flip-crop", cameras(ref)[:1], crop=crop)


def permuted(ref):
    """The same world with index axes (x', y', z') = (world y, world z, world x)."""
    arr = np.ascontiguousarray(ref.array.transpose(2, 0, 1))    # [x, z, y] = [k', j', i']
    direction = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]], float)  # columns: e_y, e_z, e_x
    spacing = (SPACING[1], SPACING[2], SPACING[0])
    return arr, direction, spacing


def test_nifti_permuted_axes(tmp_path, artifacts):
    pytest.importorskip("nibabel")
    ref = world()
    arr, d, sp = permuted(ref)
    affine = np.eye(4)
    affine[:3, :3] = d * np.array(sp)
    affine[:3, 3] = ORIGIN
    vol = open_volume(write_nifti(tmp_path / "perm.nii", arr, affine=affine))
    assert describe(vol.direction) == "ASR (axes permuted)"
    lo, hi = ref.value_range
    same_images(vol, ref, tf_for(lo, hi), artifacts, "nifti-permuted", cameras(ref), shading=True)


def test_nrrd_permuted_axes_in_lps(tmp_path, artifacts):
    pytest.importorskip("nrrd")
    ref = world()
    arr, d, sp = permuted(ref)
    flip = np.array([-1.0, -1.0, 1.0])       # the same world written in LPS coordinates
    cols = (d * np.array(sp) * flip[:, None]).T
    dirs = " ".join("({},{},{})".format(*c) for c in cols)
    path = write_nrrd(tmp_path / "perm.nrrd", arr, origin=tuple(np.multiply(ORIGIN, flip)), directions=dirs,
                      fields={"space": "left-posterior-superior"})
    vol = open_volume(path)
    np.testing.assert_allclose(vol.direction, d, atol=1e-12)
    assert vol.origin == pytest.approx(ORIGIN)
    lo, hi = ref.value_range
    same_images(vol, ref, tf_for(lo, hi), artifacts, "nrrd-permuted", cameras(ref))


def test_dicom_series_in_lps(tmp_path, artifacts):
    pytest.importorskip("pydicom")
    stored = (smooth_field((6, 9, 8), seed=5) * 1000).astype(np.int16)
    sp = (0.8, 0.7, 1.5)
    origin_lps = (12.0, -30.0, 4.0)
    write_dicom_series(tmp_path / "ct", stored, spacing=sp, origin=origin_lps)
    vol = open_volume(tmp_path / "ct")
    assert describe(vol.direction) == "LPS (x, y flipped)"
    # in RAS: x and y run the other way, so the unflipped array is reversed in both
    nz, ny, nx = stored.shape
    ref = diaphane.Volume(np.ascontiguousarray(stored[:, ::-1, ::-1]), sp,
                          (-origin_lps[0] - (nx - 1) * sp[0], -origin_lps[1] - (ny - 1) * sp[1], origin_lps[2]))
    np.testing.assert_allclose(vol.bounds, ref.bounds, atol=1e-5)
    lo, hi = ref.value_range
    same_images(vol, ref, tf_for(lo, hi), artifacts, "dicom", cameras(ref))


def rotation_z(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def rotated_camera(cam, r, origin):
    o = np.asarray(origin)
    move = lambda p: tuple(o + r @ (np.asarray(p) - o))
    return diaphane.Camera(move(cam.position), move(cam.focal_point), tuple(r @ np.asarray(cam.view_up)),
                           fov=cam.fov, projection=cam.projection, view_height=cam.view_height)


def test_rotated_volume_equals_camera_rotated_back(artifacts):
    ref = world()
    rot = diaphane.Volume(ref.array, SPACING, ORIGIN, rotation_z(30))
    lo, hi = ref.value_range
    tf = tf_for(lo, hi)
    for i, cam in enumerate(cameras(rot)):
        a = diaphane.render(rot, cam, tf, W, H, early_termination=None, shading=True)
        b = diaphane.render(ref, rotated_camera(cam, rotation_z(-30), ORIGIN), tf, W, H, early_termination=None,
                            shading=True)
        covered = (a.rgba[..., 3] > 0) | (b.rgba[..., 3] > 0)
        assert covered.sum() > 100
        err = float(np.abs(a.rgba - b.rgba)[covered].max())
        if err > TOL:
            folder = save_comparison(artifacts, f"rotated-{i}", a.rgba, b.rgba)
            raise AssertionError(f"camera {i}: max difference {err:.3g} (images in {folder})")


def test_rotation_changes_the_image():
    """A guard on the test above: a camera that is not rotated back sees another picture."""
    ref = world()
    rot = diaphane.Volume(ref.array, SPACING, ORIGIN, rotation_z(30))
    lo, hi = ref.value_range
    cam = cameras(rot)[0]
    a = diaphane.render(rot, cam, tf_for(lo, hi), W, H)
    b = diaphane.render(ref, cam, tf_for(lo, hi), W, H)
    assert np.abs(a.rgba - b.rgba).max() > 0.05


@pytest.mark.parametrize("reflected", [False, True], ids=["rotated", "reflected"])
@pytest.mark.parametrize("split", ["kd", "grid"])
def test_parallel_equals_serial_with_a_rotated_volume(artifacts, split, reflected):
    ref = world()
    r = rotation_z(30) @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])  # not a permutation of the axes
    if reflected:  # a left-handed index frame (det -1), as a flipped NIfTI axis gives
        r = r @ np.diag([-1.0, 1.0, 1.0])
    vol = diaphane.Volume(ref.array, SPACING, ORIGIN, r)
    lo, hi = vol.value_range
    tf = tf_for(lo, hi)
    cams = cameras(vol)
    c = np.array(vol.center)
    cams.append(diaphane.Camera(tuple(c + [0.4, -0.3, 0.2]), tuple(c + [-3, 2, -1]), (0, 0, 1), fov=80.0))  # inside

    def body(comm):
        rr = SortLastRenderer(comm, vol, split=split)
        return [rr.render(cam, tf, W, H, early_termination=None, shading=True, strategy="radix-k")
                for cam in cams]

    images = run_threads(3, body)[0]
    for i, (cam, img) in enumerate(zip(cams, images)):
        serial = diaphane.render(vol, cam, tf, W, H, early_termination=None, shading=True)
        err = float(np.abs(img.rgba - serial.rgba).max())
        if err > 1e-5:
            folder = save_comparison(artifacts, f"rotated-N3-{split}-{reflected}-{i}", img.rgba, serial.rgba)
            raise AssertionError(f"camera {i}: parallel differs from serial by {err:.3g} ({folder})")


def test_camera_fit_sees_a_rotated_volume_whole():
    ref = world()
    rot = diaphane.Volume(ref.array, SPACING, ORIGIN, rotation_z(45))
    cam = diaphane.Camera.fit(rot)
    np.testing.assert_allclose(cam.focal_point, rot.center)
    img = diaphane.render(rot, cam, tf_for(*rot.value_range), W, H)
    alpha = img.rgba[..., 3]
    assert alpha.max() > 0 and not alpha[0].any() and not alpha[-1].any()    # nothing cut at the border


def test_world_crop_of_a_rotated_volume_is_refused():
    ref = world()
    rot = diaphane.Volume(ref.array, SPACING, ORIGIN, rotation_z(30))
    with pytest.raises(SceneError, match="crop_space='voxel'"):
        diaphane.render(rot, None, None, 16, 16, crop=((0, 0, 0), (5, 5, 5)))
    img = diaphane.render(rot, None, None, 16, 16, crop=((1, 1, 1), (8, 9, 9)), crop_space="voxel")
    assert img.rgba[..., 3].max() > 0


def test_sheared_nifti_is_refused(tmp_path):
    pytest.importorskip("nibabel")
    affine = np.array([[1.0, 0.3, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    path = write_nifti(tmp_path / "shear.nii", world().array, affine=affine)
    with pytest.raises(DataError) as ei:
        open_volume(path)
    msg = str(ei.value)
    assert msg.startswith(path) and "shear" in msg and "xy 73.3" in msg


def test_info_prints_the_orientation(tmp_path, capsys):
    pytest.importorskip("nibabel")
    from diaphane.cli import main
    affine = np.diag([-1.0, 1, 1, 1])
    path = write_nifti(tmp_path / "f.nii", world().array, affine=affine)
    assert main(["info", path]) == 0
    out = capsys.readouterr().out
    assert "orientation      LAS (x flipped)" in out
    assert main(["info", path, "--json"]) == 0
    import json
    info = json.loads(capsys.readouterr().out)
    assert info["orientation"] == "LAS (x flipped)"
    assert info["direction"] == [[-1, 0, 0], [0, 1, 0], [0, 0, 1]]

"""The CPU kernel's fast paths change no pixel.

A volume (or a brick of one) rendered a second time is sampled from the CPU
renderer's bricked copy (``stats["bricked"]``); every voxel type then takes the
eight-lane batch, and from a transfer function's second render on a batch whose
cells cannot reach its opaque ranges is rejected before a corner is loaded
(``stats["visible_cells"]``).  Those images must equal, bit for bit, the images of the same
scenes sampled in place (``brick_budget=0``): every method, shading on and off,
early termination on and off, NaN voxels, a strided array, and one brick of a
split volume with its ghost layers.
"""

from __future__ import annotations

import numpy as np
import pytest

import diaphane
from diaphane.render import render_partial

from conftest import smooth_field

DIMS = (37, 29, 23)


def volumes():
    f = smooth_field(DIMS, seed=5)
    holes = f.copy()
    holes[4:9, 6:12, 10:15] = np.nan
    out = {dt: diaphane.Volume(smooth_field(DIMS, seed=5, dtype=dt), spacing=(0.9, 1.0, 1.2))
           for dt in ("uint8", "uint16", "int16", "float32")}
    out["nan"] = diaphane.Volume(holes)
    out["strided"] = diaphane.Volume(np.ascontiguousarray(f.transpose(2, 1, 0)).transpose(2, 1, 0))
    return out


SETTINGS = [dict(method=m) for m in ("mip", "minip", "average")] + [
    dict(), dict(shading=True), dict(early_termination=None), dict(shading=True, early_termination=None)]


@pytest.mark.parametrize("name", ["uint8", "uint16", "int16", "float32", "nan", "strided"])
def test_bricked_copy_changes_nothing(name):
    vol = volumes()[name]
    lo, hi = vol.value_range
    tf = diaphane.TransferFunction.preset("viridis", (lo, hi), "bands", 0.6)
    cam = diaphane.Camera.fit(vol, azimuth=35, elevation=25)
    first = diaphane.render(vol, cam, tf, 48, 40)
    assert not first.stats["bricked"], "a volume rendered once is sampled in place"
    for kw in SETTINGS:
        fast = diaphane.render(vol, cam, tf, 48, 40, **kw)
        assert fast.stats["bricked"]
        slow = diaphane.render(vol, cam, tf, 48, 40, brick_budget=0, **kw)
        assert not slow.stats["bricked"]
        # the mask is built for (and read by) composite only
        assert fast.stats["visible_cells"] == ("method" not in kw) and not slow.stats["visible_cells"]
        assert np.array_equal(fast.rgba, slow.rgba, equal_nan=True), f"{name} {kw}"
        assert fast.stats["samples"] == slow.stats["samples"], f"{name} {kw}"
        if fast.scalar is not None:
            assert np.array_equal(fast.scalar, slow.scalar, equal_nan=True), f"{name} {kw}"
    assert fast.rgba[..., 3].max() > 0.05


def test_bricked_copy_of_one_brick():
    vol = diaphane.Volume(smooth_field(DIMS, seed=6, dtype="int16"), spacing=(1.0, 0.8, 1.1))
    lo, hi = vol.value_range
    tf = diaphane.TransferFunction.preset("bone", (lo, hi), "ramp", 0.4)
    cam = diaphane.Camera.fit(vol, azimuth=-50, elevation=10)
    brick = diaphane.Brick.of(vol, ((9, 30), (4, 20), (0, 15)), shading=True)
    imgs = [render_partial(brick, cam, tf, 50, 44, shading=True, early_termination=None) for _ in range(2)]
    slow = render_partial(brick, cam, tf, 50, 44, shading=True, early_termination=None, brick_budget=0)
    assert imgs[1].stats["bricked"] and not slow.stats["bricked"]
    assert np.array_equal(imgs[1].rgba, slow.rgba) and np.array_equal(imgs[0].rgba, slow.rgba)
    assert slow.rgba[..., 3].max() > 0.05


def test_brick_budget_is_respected():
    vol = diaphane.Volume(smooth_field(DIMS, seed=7))
    tf = diaphane.TransferFunction.default_for_range(vol.value_range)
    small = 1000  # bytes: far below the copy's size
    for _ in range(3):
        img = diaphane.render(vol, None, tf, 16, 16, brick_budget=small)
    assert not img.stats["bricked"]

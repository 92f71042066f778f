"""Closed-form oracles: projections along an axis equal numpy reductions.

An orthographic view along a grid axis, with pixel centres on voxel columns and
the lattice on voxel planes (camera plane an exact multiple of dt away, spacing
and positions exactly representable), samples exactly the voxels: ``mip`` must
equal ``numpy.max`` along the axis and ``minip`` ``numpy.min``, bit for bit,
including the volume's far face; with a step of one plane spacing, ``average``
equals ``numpy.mean`` to float32 rounding.
"""

from __future__ import annotations

import numpy as np
import pytest

import diaphane

from conftest import smooth_field

# view axis -> (in-plane spacing, view-axis spacing)
CASES = [(axis, sign) for axis in range(3) for sign in (+1, -1)]


def axis_view(vol, axis, sign):
    """Camera on the `sign` side of `axis`, looking back along it; returns the
    camera, image size and a function mapping the numpy reduction to the image."""
    nx, ny, nz = vol.dims
    c = np.array(vol.center)
    lo, hi = vol.bounds
    pos = c.copy()
    pos[axis] = (hi[axis] + 4.0) if sign > 0 else (lo[axis] - 4.0)
    # in-plane axes: (right, up) chosen so the image maps simply onto the array
    if axis == 2:
        up = (0, 1, 0)
        size = (nx, ny)
    elif axis == 1:
        up = (0, 0, 1)
        size = (nx, nz)
    else:
        up = (0, 0, 1)
        size = (ny, nz)
    h = size[1] * vol.spacing[{2: 1, 1: 2, 0: 2}[axis]]
    cam = diaphane.Camera(tuple(pos), tuple(c), up, projection="orthographic", view_height=h)
    return cam, size


def reduce_to_image(arr, axis, sign, fn):
    """Apply fn over the view axis and lay the result out as the camera sees it."""
    zyx_axis = 2 - axis
    r = fn(arr, axis=zyx_axis)  # 2D
    if axis == 2:      # r[y, x]; right = +x (looking down -z with up +y) when sign>0
        img = r[::-1, :]
        return img if sign > 0 else img[:, ::-1]
    if axis == 1:      # r[z, x]; looking along -y from +y: right = -x
        img = r[::-1, :]
        return img[:, ::-1] if sign > 0 else img
    img = r[::-1, :]   # r[z, y]; looking along -x from +x: right = +y
    return img if sign > 0 else img[:, ::-1]


def volume_for(axis, dtype):
    # in-plane spacings equal (square pixels), the view axis different (anisotropic)
    sp = [0.5, 0.5, 0.5]
    sp[axis] = 2.0
    dims = (12, 10, 8)
    arr = smooth_field(dims, seed=axis, dtype=dtype)
    # put the extreme values on the two outer faces of the view axis
    sl_far = [slice(None)] * 3
    sl_near = [slice(None)] * 3
    sl_far[2 - axis] = -1
    sl_near[2 - axis] = 0
    top = np.array(np.iinfo(dtype).max if np.dtype(dtype).kind in "ui" else 2.0, dtype)
    bottom = np.array(np.iinfo(dtype).min if np.dtype(dtype).kind in "ui" else -1.0, dtype)
    arr[tuple(sl_far)][::3, ::2] = top
    arr[tuple(sl_near)][1::3, ::2] = top
    arr[tuple(sl_far)][1::2, 1::3] = bottom
    return diaphane.Volume(arr, spacing=tuple(sp), origin=(1.0, -2.0, 3.0))


@pytest.mark.parametrize("dtype", [np.float32, np.uint8, np.uint16, np.int16])
@pytest.mark.parametrize("axis,sign", CASES)
def test_mip_and_minip_equal_numpy_along_an_axis(axis, sign, dtype):
    vol = volume_for(axis, dtype)
    cam, (w, h) = axis_view(vol, axis, sign)
    tf = diaphane.TransferFunction.preset("grayscale", vol.value_range)
    for method, fn in (("mip", np.max), ("minip", np.min)):
        img = diaphane.render(vol, cam, tf, w, h, step=0.5, method=method, early_termination=None)
        expected = reduce_to_image(vol.array, axis, sign, fn).astype(np.float32)
        assert img.scalar.shape == expected.shape
        assert np.array_equal(img.scalar, expected), (
            f"{method} along {'xyz'[axis]}{'+' if sign > 0 else '-'}: max error "
            f"{np.abs(img.scalar - expected).max()}")
    # the far-face values are in the image (not cut off by the lattice)
    assert float(img.scalar.min()) == float(vol.array.min())


@pytest.mark.parametrize("axis,sign", CASES)
def test_average_equals_numpy_mean(axis, sign):
    vol = volume_for(axis, np.float32)
    cam, (w, h) = axis_view(vol, axis, sign)
    tf = diaphane.TransferFunction.preset("grayscale", vol.value_range)
    # one sample per voxel plane: dt = spacing of the view axis = 4 * min(spacing)
    img = diaphane.render(vol, cam, tf, w, h, step=4.0, method="average")
    expected = reduce_to_image(vol.array.astype(np.float64), axis, sign, np.mean)
    np.testing.assert_allclose(img.scalar, expected, rtol=1e-6, atol=1e-6)


def test_projection_colours_come_from_the_colour_map():
    vol = volume_for(2, np.float32)
    cam, (w, h) = axis_view(vol, 2, +1)
    lo, hi = vol.value_range
    tf = diaphane.TransferFunction(colors=[(lo, 0, 0, 0), (hi, 1, 0.5, 0)], opacities=[(lo, 0), (hi, 0)])
    img = diaphane.render(vol, cam, tf, w, h, method="mip")
    expected_r = (img.scalar - lo) / (hi - lo)
    np.testing.assert_allclose(img.rgba[..., 0], expected_r, atol=2e-3)
    np.testing.assert_allclose(img.rgba[..., 1], expected_r * 0.5, atol=2e-3)
    assert np.all(img.rgba[..., 3] == 1.0)

"""Seam-free splitting: bricks composited in visibility order equal the whole.

These are the properties distributed rendering stands on (DESIGN §2).  A volume
split by a kd-tree into 2, 3, 5 and 8 uneven bricks with ghost layers, each
brick rendered alone into its screen rectangle and the partials composited with
``over`` (or max / min / sum) in visibility order, must equal the render of the
whole volume.  Tolerance 1e-5: the only difference allowed is the order of
float32 operations (``over`` of partial sums instead of one running sum), whose
error is a few ulps of values <= 1; any lost or doubled sample layer changes
pixels by >= 1e-3 with these transfer functions.
"""

from __future__ import annotations

import numpy as np
import pytest

import diaphane
from diaphane import _native
from diaphane.composite.blend import composite_in_order
from diaphane.decompose.kdtree import KdTree, grid_split
from diaphane.render import finish, render_partial

from conftest import save_comparison, smooth_field

DIMS = (13, 11, 9)
SPACING = (0.7, 1.0, 1.3)
ORIGIN = (-4.0, 2.0, 1.5)
W, H = 37, 29


def make_volume(dtype=np.float32):
    return diaphane.Volume(smooth_field(DIMS, seed=3, dtype=dtype), spacing=SPACING, origin=ORIGIN)


def tf_for(vol):
    lo, hi = vol.value_range
    w = hi - lo
    return diaphane.TransferFunction(
        colors=[(lo, 0.1, 0.2, 0.9), (lo + 0.5 * w, 0.9, 0.8, 0.1), (hi, 1.0, 0.2, 0.1)],
        opacities=[(lo, 0.0), (lo + 0.3 * w, 0.05), (lo + 0.6 * w, 0.4), (hi, 0.2)],
        domain=(lo, hi))


def cameras(vol):
    c = np.array(vol.center)
    d = vol.diagonal
    out = {}
    for name, direction in {"front": (0.2, -1, 0.3), "back": (-0.3, 1, -0.2), "left": (-1, 0.1, 0.4),
                            "top": (0.1, 0.2, 1), "below": (0.3, -0.2, -1), "oblique": (1, 1, 1)}.items():
        v = np.array(direction, float)
        v /= np.linalg.norm(v)
        out[name] = diaphane.Camera(tuple(c + v * 1.6 * d), tuple(c), (0, 0, 1) if name not in (
            "top", "below") else (0, 1, 0), fov=35.0)
    # eye inside the volume, off-centre, looking across a split plane
    out["inside"] = diaphane.Camera(tuple(c + np.array([0.9, -0.7, 0.4])), tuple(c + np.array([-3, 2, -1])),
                                    (0, 0, 1), fov=80.0)
    # orthographic: the order goes by the view direction, not by the eye's side
    # of a split plane; an eye inside the box, and one between the x planes of
    # the splits whose rays still cross them
    out["ortho-inside"] = diaphane.Camera(tuple(c + np.array([0.9, -0.7, 0.4])), tuple(c + np.array([-3, 2, -1])),
                                          (0, 0, 1), projection="orthographic", view_height=d)
    out["ortho-between"] = diaphane.Camera(tuple(c + np.array([-0.2, -40, 0.5])), tuple(c + np.array([3, 0, -1])),
                                           (0, 0, 1), projection="orthographic", view_height=d)
    return out


def render_split(vol, tree, cam, tf, width, height, method, shading, use_rects=True):
    order = tree.visibility_order(cam, vol.origin)
    partials = []
    for part in order:
        brick = diaphane.Brick.of(vol, tree.leaves[part], shading=shading)
        rect = None
        if use_rects:
            lo, hi = brick.bounds
            rect = _native.box_rect(cam.native(), width, height, lo, hi)
            if rect[2] <= rect[0]:
                continue
        partials.append(render_partial(brick, cam, tf, width, height, method=method, shading=shading,
                                       early_termination=None, rect=rect))
    return finish(composite_in_order(partials, method, (width, height)), tf)


def check_equal(whole, split, artifacts, name, tol=1e-5):
    diff = np.abs(whole.rgba - split.rgba)
    if diff.max() > tol:
        folder = save_comparison(artifacts, name, split.rgba, whole.rgba)
        raise AssertionError(f"{name}: max difference {diff.max():.3g} > {tol} "
                             f"(images in {folder})")
    if whole.scalar is not None:
        a, b = whole.scalar, split.scalar
        assert np.array_equal(np.isnan(a), np.isnan(b)), f"{name}: hit masks differ"
        m = ~np.isnan(a)
        assert np.allclose(a[m], b[m], rtol=1e-5, atol=1e-6), f"{name}: scalars differ"


@pytest.mark.parametrize("n", [2, 3, 5, 8])
@pytest.mark.parametrize("method", ["composite", "mip", "minip", "average"])
def test_kd_bricks_composite_to_the_whole(n, method, artifacts):
    vol = make_volume()
    tf = tf_for(vol)
    tree = KdTree(vol.dims, n, spacing=vol.spacing)
    for cname, cam in cameras(vol).items():
        whole = diaphane.render(vol, cam, tf, W, H, method=method, early_termination=None)
        split = render_split(vol, tree, cam, tf, W, H, method, False)
        check_equal(whole, split, artifacts, f"{method}-{n}-{cname}")
        assert whole.rgba[..., 3].max() > 0.05, "the scene must not be empty"


@pytest.mark.parametrize("n", [2, 5, 8])
def test_shaded_bricks_composite_to_the_whole(n, artifacts):
    vol = make_volume(np.uint16)
    tf = tf_for(vol)
    tree = KdTree(vol.dims, n, spacing=vol.spacing)
    for cname, cam in cameras(vol).items():
        whole = diaphane.render(vol, cam, tf, W, H, shading=True, early_termination=None)
        split = render_split(vol, tree, cam, tf, W, H, "composite", True)
        check_equal(whole, split, artifacts, f"shaded-{n}-{cname}")


def test_uneven_weighted_and_grid_splits(artifacts):
    vol = make_volume(np.uint8)
    tf = tf_for(vol)
    cam = cameras(vol)["oblique"]
    whole = diaphane.render(vol, cam, tf, W, H, early_termination=None)
    for tree in (KdTree(vol.dims, 5, weights=[1, 3, 0.5, 2, 1], spacing=vol.spacing),
                 grid_split(vol.dims, 6, vol.spacing), grid_split(vol.dims, 8, vol.spacing)):
        sizes = {np.prod([b - a for a, b in box]) for box in tree.leaves}
        assert len(tree.leaves) == tree.n
        split = render_split(vol, tree, cam, tf, W, H, "composite", False)
        check_equal(whole, split, artifacts, f"tree-{tree.n}-{len(sizes)}")


@pytest.mark.parametrize("method", ["composite", "mip", "average"])
def test_rays_lying_in_brick_faces(method, artifacts):
    """Orthographic view along z with pixel centres on voxel planes: rays run
    exactly inside the x and y brick faces; no layer may be counted twice or lost."""
    # unit pixel size needs sx == sy == 1: pixel centres then fall on voxel planes
    vol = diaphane.Volume(make_volume().array, spacing=(1.0, 1.0, 1.3), origin=ORIGIN)
    tf = tf_for(vol)
    nx, ny, _ = vol.dims
    c = np.array(vol.center)
    cam = diaphane.Camera((c[0], c[1], vol.bounds[1][2] + 2.0), tuple(c), (0, 1, 0),
                          projection="orthographic", view_height=float(ny))
    # pixel centres: x = c_x + (px + 0.5 - nx/2) = origin_x + px  -> on voxel planes
    for n in (2, 3, 5, 8):
        tree = KdTree(vol.dims, n, spacing=vol.spacing)
        whole = diaphane.render(vol, cam, tf, nx, ny, method=method, early_termination=None)
        split = render_split(vol, tree, cam, tf, nx, ny, method, False)
        check_equal(whole, split, artifacts, f"faces-{method}-{n}")
        assert (whole.rgba[..., 3] > 0).all(), "every ray runs through the volume"


def test_strips_and_tiles_paste_exactly():
    vol = make_volume()
    tf = tf_for(vol)
    for cam in cameras(vol).values():
        whole = diaphane.render(vol, cam, tf, W, H, shading=True)
        pasted = np.zeros_like(whole.rgba)
        # uneven strips
        for y0, y1 in [(0, 5), (5, 6), (6, 17), (17, H)]:
            part = diaphane.render(vol, cam, tf, W, H, shading=True, rect=(0, y0, W, y1))
            assert part.rgba.shape == (y1 - y0, W, 4)
            pasted[y0:y1] = part.rgba
        assert np.array_equal(pasted, whole.rgba)
        # tiles of odd sizes, and other task shapes
        pasted[:] = 0
        for y0 in range(0, H, 7):
            for x0 in range(0, W, 9):
                r = (x0, y0, min(x0 + 9, W), min(y0 + 7, H))
                pasted[r[1]:r[3], r[0]:r[2]] = diaphane.render(vol, cam, tf, W, H, shading=True, rect=r).rgba
        assert np.array_equal(pasted, whole.rgba)
        for tile in [(W, 1), (1, 1), (5, 3)]:
            assert np.array_equal(diaphane.render(vol, cam, tf, W, H, shading=True, tile=tile).rgba, whole.rgba)


def test_visibility_order_is_front_to_back():
    """For any camera, a brick earlier in the order is never behind a later one
    along a ray (checked by sampling points along rays)."""
    tree = KdTree((40, 30, 20), 7)
    rng = np.random.default_rng(1)
    for _ in range(40):
        eye = rng.uniform(-20, 60, 3)
        cam = diaphane.Camera(tuple(eye), tuple(rng.uniform(0, 30, 3)), (0, 0, 1), fov=60)
        order = tree.visibility_order(cam)
        rank = {part: i for i, part in enumerate(order)}
        for _ in range(20):
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            seen = []
            for t in np.linspace(0, 120, 600):
                p = eye + t * d
                for part, box in enumerate(tree.leaves):
                    if all(lo <= p[a] < hi for a, (lo, hi) in enumerate(box)):
                        if not seen or seen[-1] != part:
                            seen.append(part)
            assert [rank[s] for s in seen] == sorted(rank[s] for s in seen)

"""Unstructured meshes: reading, splitting, and cell projection against an
independent numpy ray–tetrahedron integrator (tests/mesh_reference.py)."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import warnings

import numpy as np
import pytest

import diaphane
from diaphane.errors import DataError, DataWarning, SceneError

sys.path.insert(0, os.path.dirname(__file__))
import mesh_reference as ref  # noqa: E402

# Max abs error on covered pixels (premultiplied RGBA), from the issue: the
# reference's own error (48 sub-steps per segment) is ~1e-5, the renderer's
# quadrature ~1e-6, so 2e-3 leaves room only for wrong geometry or order.
TOL = 2e-3


def field(p):
    p = np.asarray(p, float)
    return 0.5 + 0.35 * np.sin(2.1 * p[..., 0] + 0.7) * np.cos(1.7 * p[..., 1]) + 0.25 * p[..., 2]


def hex_block(n=8, keep=lambda i, j, k: True, seed=3, size=1.0):
    """Hexahedra on an n^3 grid over [0, size]^3 (those ``keep`` accepts), with
    the points numbered at random so the split is exercised on every rotation."""
    g = np.linspace(0, size, n + 1)
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    pts = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)
    perm = np.random.default_rng(seed).permutation(len(pts))
    new_id = np.empty_like(perm)
    new_id[perm] = np.arange(len(pts))
    idx = lambda i, j, k: (k * (n + 1) + j) * (n + 1) + i  # noqa: E731
    hexes = []
    for k in range(n):
        for j in range(n):
            for i in range(n):
                if keep(i, j, k):
                    c = [idx(i, j, k), idx(i + 1, j, k), idx(i + 1, j + 1, k), idx(i, j + 1, k)]
                    hexes.append(c + [v + (n + 1) ** 2 for v in c])
    hexes = new_id[np.array(hexes)]
    pts = pts[perm]
    return diaphane.Mesh(pts, {"hexahedron": hexes}, point_data={"f": field(pts).astype(np.float32)})


def l_block(n=8):
    return hex_block(n, lambda i, j, k: not (i >= n // 2 and k >= n // 2))


def holed_block(n=8):
    # a square tunnel through the block along y: rays leave and re-enter it
    return hex_block(n, lambda i, j, k: not (3 <= i < 5 and 2 <= k < 5))


def tf():
    return diaphane.TransferFunction(colors=[(0.0, 0.1, 0.3, 0.9), (0.55, 0.9, 0.8, 0.2), (1.2, 0.9, 0.1, 0.1)],
                                     opacities=[(0.0, 0.02), (0.5, 0.25), (0.8, 0.6), (1.2, 0.3)],
                                     domain=(0.0, 1.2))


def reference(mesh, cam, w, h, method="composite", u=0.2):
    tets, parent = mesh.tetrahedra()
    return ref.render(mesh.points, tets, mesh.point_data["f"], cam, tf(), w, h, u, method=method)


CAMERAS = {
    "perspective": lambda m: diaphane.Camera.fit(m, -60, 30),
    "orthographic": lambda m: diaphane.Camera.fit(m, -60, 30, projection="orthographic"),
    "perspective-inside": lambda m: diaphane.Camera((0.15, 0.35, 0.2), (0.9, 0.8, 0.7), (0, 0, 1), fov=75),
    "orthographic-inside": lambda m: diaphane.Camera((0.2, 0.3, 0.4), (0.8, 0.9, 0.7), (0, 0, 1),
                                                     projection="orthographic", view_height=1.2),
}
MESHES = {"convex": hex_block, "l-shaped": l_block, "holed": holed_block}


@pytest.mark.parametrize("shape", list(MESHES))
@pytest.mark.parametrize("view", list(CAMERAS))
def test_composite_matches_the_reference(shape, view):
    mesh = MESHES[shape]()
    cam = CAMERAS[view](mesh)
    w, h = 32, 24
    img = diaphane.render(mesh, cam, tf(), w, h, early_termination=None, unit_distance=0.2)
    want = reference(mesh, cam, w, h)
    covered = (want[..., 3] > 0) | (img.rgba[..., 3] > 0)
    assert covered.sum() > w * h // 4
    err = np.abs(img.rgba - want)[covered].max()
    assert err <= TOL, f"{shape} {view}: max abs error {err:.2e}"
    if shape != "convex" and "inside" not in view:
        assert img.stats["gap_edges"] > 0  # rays leave the mesh and enter it again


@pytest.mark.parametrize("view", ["perspective", "perspective-inside", "orthographic"])
def test_cells_of_zero_opacity_are_skipped_and_change_nothing(view):
    # a band of opacity: cells whose values all lie where the opacity is zero
    # are not rasterised; the image still matches the reference, and a band
    # whose floor is a little above zero draws every cell
    mesh = holed_block(8)
    cam = CAMERAS[view](mesh)
    w, h = 32, 24
    colors = [(0.0, 0.1, 0.3, 0.9), (0.55, 0.9, 0.8, 0.2), (1.2, 0.9, 0.1, 0.1)]
    band = diaphane.TransferFunction(colors=colors, opacities=[(0.0, 0.0), (0.5, 0.0), (0.6, 0.7), (0.7, 0.0), (1.2, 0.0)],
                                     domain=(0.0, 1.2))
    floor = diaphane.TransferFunction(colors=colors, opacities=[(0.0, 1e-3), (0.5, 1e-3), (0.6, 0.7), (0.7, 1e-3), (1.2, 1e-3)],
                                      domain=(0.0, 1.2))
    img = diaphane.render(mesh, cam, band, w, h, early_termination=None, unit_distance=0.2)
    tets, _ = mesh.tetrahedra()
    want = ref.render(mesh.points, tets, mesh.point_data["f"], cam, band, w, h, 0.2)
    covered = (want[..., 3] > 0) | (img.rgba[..., 3] > 0)
    assert covered.sum() > w * h // 8
    assert np.abs(img.rgba - want)[covered].max() <= TOL
    every = diaphane.render(mesh, cam, floor, w, h, early_termination=None, unit_distance=0.2)
    assert img.stats["segments"] < 0.8 * every.stats["segments"], (img.stats["segments"], every.stats["segments"])
    # threads and strips still agree bit for bit
    two = diaphane.render(mesh, cam, band, w, h, early_termination=None, unit_distance=0.2, threads=2)
    assert np.array_equal(img.rgba, two.rgba)


def test_degenerate_views_are_counted_once():
    mesh = hex_block(4)
    # the eye on a vertex shared by many cells
    cam = diaphane.Camera((0.5, 0.5, 0.5), (0.9, 0.8, 0.7), (0, 0, 1), fov=80)
    img = diaphane.render(mesh, cam, tf(), 24, 18, early_termination=None, unit_distance=0.2)
    assert np.abs(img.rgba - reference(mesh, cam, 24, 18)).max() <= TOL
    # a view along an axis with pixel centres on the cells' faces: each ray
    # lying in a face is counted for one of its two cells (the reference,
    # which would count it for both, looks along a ray moved by 1e-9)
    cam = diaphane.Camera((0.5, -3, 0.5), (0.5, 0, 0.5), (0, 0, 1), projection="orthographic", view_height=1.0)
    moved = diaphane.Camera((0.5 + 1e-9, -3, 0.5 + 1.3e-9), (0.5 + 1e-9, 0, 0.5 + 1.3e-9), (0, 0, 1),
                            projection="orthographic", view_height=1.0)
    img = diaphane.render(mesh, cam, tf(), 16, 16, early_termination=None, unit_distance=0.2)
    assert np.abs(img.rgba - reference(mesh, moved, 16, 16)).max() <= TOL


@pytest.mark.parametrize("method", ["mip", "minip", "average"])
@pytest.mark.parametrize("view", ["perspective", "orthographic-inside"])
def test_projections_match_the_reference(method, view):
    mesh = holed_block(6)
    cam = CAMERAS[view](mesh)
    w, h = 24, 18
    img = diaphane.render(mesh, cam, tf(), w, h, method=method)
    want = reference(mesh, cam, w, h, method=method)
    hit = ~np.isnan(want)
    assert np.array_equal(hit, ~np.isnan(img.scalar))
    assert np.abs(img.scalar[hit] - want[hit]).max() < 1e-5


PLANES = [((0.5, 0.5, 0.45), (0.3, -1.0, 0.8)), ((0.62, 0.5, 0.5), (-1.0, 0.2, 0.1))]


@pytest.mark.parametrize("shape", ["convex", "holed"])
@pytest.mark.parametrize("view", list(CAMERAS))
def test_clip_planes_cut_each_ray_where_the_reference_does(shape, view):
    """Clip planes (DESIGN §6) on a mesh keep the part of each ray on the planes'
    non-negative sides, exactly: the reference clips its rays' parameter range
    by the same planes.  Projections clip the same way; a crop box is its six
    axis planes; threads and strips still agree bit for bit."""
    mesh = MESHES[shape]()
    cam = CAMERAS[view](mesh)
    w, h = 32, 24
    tets, _ = mesh.tetrahedra()
    img = diaphane.render(mesh, cam, tf(), w, h, early_termination=None, unit_distance=0.2, clip_planes=PLANES)
    want = ref.render(mesh.points, tets, mesh.point_data["f"], cam, tf(), w, h, 0.2, clip_planes=PLANES)
    covered = (want[..., 3] > 0) | (img.rgba[..., 3] > 0)
    assert covered.sum() > w * h // 8
    err = np.abs(img.rgba - want)[covered].max()
    assert err <= TOL, f"{shape} {view}: max abs error {err:.2e}"
    whole = diaphane.render(mesh, cam, tf(), w, h, early_termination=None, unit_distance=0.2)
    assert np.abs(whole.rgba - img.rgba).max() > 0.05, "the planes cut nothing away"
    if view == "perspective":
        mip = diaphane.render(mesh, cam, tf(), w, h, method="mip", clip_planes=PLANES)
        want = ref.render(mesh.points, tets, mesh.point_data["f"], cam, tf(), w, h, 0.2, method="mip",
                          clip_planes=PLANES)
        hit = ~np.isnan(want)
        assert np.array_equal(hit, ~np.isnan(mip.scalar))
        assert np.abs(mip.scalar[hit] - want[hit]).max() < 1e-5
        box = ((0.1, 0.2, 0.15), (0.8, 0.7, 0.9))
        axes = [(box[0], (1, 0, 0)), (box[0], (0, 1, 0)), (box[0], (0, 0, 1)),
                (box[1], (-1, 0, 0)), (box[1], (0, -1, 0)), (box[1], (0, 0, -1))]
        cropped = diaphane.render(mesh, cam, tf(), w, h, crop=box, unit_distance=0.2)
        assert np.array_equal(cropped.rgba, diaphane.render(mesh, cam, tf(), w, h, clip_planes=axes,
                                                            unit_distance=0.2).rgba)
        with pytest.raises(diaphane.SceneError, match="no voxels"):
            diaphane.render(mesh, cam, tf(), w, h, crop=box, crop_space="voxel")
        one = diaphane.render(mesh, cam, tf(), w, h, clip_planes=PLANES, threads=1)
        two = diaphane.render(mesh, cam, tf(), w, h, clip_planes=PLANES, threads=2)
        strip = diaphane.render(mesh, cam, tf(), w, h, clip_planes=PLANES, rect=(0, 5, w, 17))
        assert np.array_equal(one.rgba, two.rgba) and np.array_equal(strip.rgba, one.rgba[5:17])


def test_clip_planes_and_crop_on_a_volume_by_projection():
    """renderer='projection' on a regular volume clips like the ray caster (fine
    step, ERT off), for planes and for a crop in voxels of an oriented volume."""
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    vol = diaphane.Volume(wavy(20), spacing=(0.1, 0.12, 0.09), origin=(1, 2, 3), direction=rot)
    t = diaphane.TransferFunction.preset("viridis", vol.value_range, "ramp", 0.25)
    cam = diaphane.Camera.fit(vol, 60, 15)
    c = tuple(vol.center)
    for kw in (dict(clip_planes=[(c, (0.3, 1.0, -0.4))]), dict(crop=((3, 2, 4), (15, 17, 12)), crop_space="voxel")):
        ray = diaphane.render(vol, cam, t, 64, 56, step=0.05, early_termination=None, **kw)
        proj = diaphane.render(vol, cam, t, 64, 56, renderer="projection", early_termination=None, **kw)
        near_the_ray_caster(proj, ray, kw)
        whole = diaphane.render(vol, cam, t, 64, 56, renderer="projection", early_termination=None)
        assert np.abs(whole.rgba - proj.rgba).max() > 0.05, kw


def test_threads_and_strips_change_no_bit():
    mesh = holed_block(8)
    for cam in (CAMERAS["perspective"](mesh), CAMERAS["perspective-inside"](mesh)):
        full = diaphane.render(mesh, cam, tf(), 64, 48, threads=1)
        two = diaphane.render(mesh, cam, tf(), 64, 48, threads=2)
        assert np.array_equal(full.rgba, two.rgba)
        for y0, y1 in ((0, 5), (5, 30), (30, 48)):
            strip = diaphane.render(mesh, cam, tf(), 64, 48, rect=(0, y0, 64, y1), threads=2)
            assert strip.rgba.shape == (y1 - y0, 64, 4)
            assert np.array_equal(strip.rgba, full.rgba[y0:y1])
        tile = diaphane.render(mesh, cam, tf(), 64, 48, rect=(10, 7, 41, 33))
        assert np.array_equal(tile.rgba, full.rgba[7:33, 10:41])


def test_instruction_sets_change_no_bit(tmp_path):
    """The cell projector's AVX2 build (its coverage loop and its integration
    lanes) gives the portable build's image bit for bit, every method."""
    code = (
        "import sys, numpy as np\n"
        "sys.path.insert(0, %r)\n"
        "import diaphane, test_mesh as tm\n"
        "mesh = tm.holed_block(8)\n"
        "out = {}\n"
        "for view in ('perspective', 'perspective-inside', 'orthographic'):\n"
        "    cam = tm.CAMERAS[view](mesh)\n"
        "    for method in ('composite', 'mip', 'average'):\n"
        "        for et in (0.99, None):\n"
        "            img = diaphane.render(mesh, cam, tm.tf(), 48, 40, method=method, early_termination=et)\n"
        "            out[f'{view}-{method}-{et}'] = img.rgba\n"
        "np.savez(sys.argv[1], **out)\n"
        "print(diaphane._native.isa())\n" % os.path.dirname(__file__))
    outs = {}
    for isa in ("auto", "baseline"):
        path = tmp_path / f"{isa}.npz"
        r = subprocess.run([sys.executable, "-c", code, str(path)], env=dict(os.environ, DIAPHANE_ISA=isa),
                           capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        outs[isa] = (r.stdout.strip(), dict(np.load(path)))
    assert outs["baseline"][0] == "baseline"
    base = outs["baseline"][1]
    assert len(base) == 18 and base["perspective-composite-None"][..., 3].max() > 0.2
    for key, img in outs["auto"][1].items():
        assert np.array_equal(img, base[key]), f"{key}: {outs['auto'][0]} and baseline differ"


def sticks():
    """Three tilted planks, each over the next where they cross: seen from
    above they are in front of one another in a cycle."""
    pts, hexes = [], []
    for k in range(3):
        a = np.array([math.cos(2 * math.pi * k / 3), math.sin(2 * math.pi * k / 3)])
        b = np.array([math.cos(2 * math.pi * (k + 1) / 3), math.sin(2 * math.pi * (k + 1) / 3)])
        d = (b - a) / np.linalg.norm(b - a)
        n = np.array([-d[1], d[0]]) * 0.12
        s, e = a - 0.35 * d, b + 0.35 * d
        base = len(pts)
        for (xy, z) in ((s, 0.0), (e, 1.0)):
            for corner in (xy - n, xy + n):
                pts.append([corner[0], corner[1], z])
        # bottom (z) and top (z + 0.1) of the plank, VTK hexahedron order
        pts += [[p[0], p[1], p[2] + 0.1] for p in pts[base:base + 4]]
        c = [base + 0, base + 2, base + 3, base + 1]
        hexes.append(c + [v + 4 for v in c])
    pts = np.array(pts)
    return diaphane.Mesh(pts, {"hexahedron": np.array(hexes)}, point_data={"f": (0.3 + 0.6 * pts[:, 2])})


def test_cycles_are_found_and_drawn_in_depth_order():
    mesh = sticks()
    cam = diaphane.Camera((0.0, 0.0, 5.0), (0.0, 0.0, 0.0), (0, 1, 0), projection="orthographic", view_height=2.8)
    w, h = 40, 40
    img = diaphane.render(mesh, cam, tf(), w, h, early_termination=None, unit_distance=0.2)
    assert img.stats["cycles"] >= 1 and img.stats["cycle_cells"] >= 3
    want = ref.render(mesh.points, mesh.tetrahedra()[0], mesh.point_data["f"], cam, tf(), w, h, 0.2)
    assert np.abs(img.rgba - want).max() <= TOL
    assert np.array_equal(img.rgba, diaphane.render(mesh, cam, tf(), w, h, early_termination=None,
                                                    unit_distance=0.2, threads=1).rgba)


def wavy(n):
    """A smooth field on n³ points of [-1, 1]³, indexed [z, y, x]."""
    g = np.linspace(-1, 1, n)
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    return (0.5 + 0.4 * np.sin(2 * x) * np.cos(1.5 * y) + 0.2 * z).astype(np.float32)


def near_the_ray_caster(proj, ray, what=""):
    """Cell projection against the ray caster at a fine step: mean ≤ 1/255, p99 ≤ 8/255."""
    err = np.abs(proj.rgba - ray.rgba)
    assert err.mean() <= 1 / 255 and np.percentile(err, 99) <= 8 / 255, (what, err.mean(), np.percentile(err, 99))


def test_projection_of_a_volume_matches_the_ray_caster():
    n = 24
    vol = diaphane.Volume(wavy(n), spacing=(2 / (n - 1),) * 3, origin=(-1, -1, -1))
    t = diaphane.TransferFunction.preset("viridis", vol.value_range, "ramp", 0.25)
    cam = diaphane.Camera.fit(vol, 30, 20)
    ray = diaphane.render(vol, cam, t, 96, 80, step=0.05, early_termination=None)
    proj = diaphane.render(vol, cam, t, 96, 80, renderer="projection", early_termination=None)
    near_the_ray_caster(proj, ray)
    mip = diaphane.render(vol, cam, t, 48, 40, method="mip", renderer="projection")
    assert np.nanmax(np.abs(mip.scalar - diaphane.render(vol, cam, t, 48, 40, method="mip", step=0.05).scalar)) < 0.02


@pytest.mark.parametrize("direction", [[[0, -1, 0], [1, 0, 0], [0, 0, 1]], [[1, 0, 0], [0, -1, 0], [0, 0, 1]],
                                       [[0.36, 0.48, -0.8], [-0.8, 0.6, 0], [0.48, 0.64, 0.6]]],
                         ids=["rotation", "reflection", "oblique"])
def test_projection_of_an_oriented_volume_stands_where_the_ray_caster_samples(direction):
    """A volume's direction (DESIGN §6) places its cells in the world for cell
    projection as for the ray caster (a reflection keeps the cells' orientation)."""
    n = 20
    vol = diaphane.Volume(wavy(n), spacing=(0.1, 0.12, 0.09), origin=(1, 2, 3), direction=np.array(direction, float))
    t = diaphane.TransferFunction.preset("viridis", vol.value_range, "ramp", 0.25)
    cam = diaphane.Camera.fit(vol, 60, 15)
    ray = diaphane.render(vol, cam, t, 64, 56, step=0.05, early_termination=None)
    proj = diaphane.render(vol, cam, t, 64, 56, renderer="projection", early_termination=None)
    assert proj.stats["cells"] == 6 * (n - 1) ** 3 and proj.stats["kept"] > 0
    near_the_ray_caster(proj, ray)


@pytest.mark.filterwarnings("ignore:.*NaN voxels")
def test_projection_of_a_volume_with_nan_drops_the_cells_the_ray_caster_drops():
    """A NaN voxel makes the eight voxel cells around it transparent (DESIGN §2):
    cell projection drops all six tetrahedra of each such cell, so it matches the
    ray caster (it used to drop only the tetrahedra touching the NaN corner)."""
    n = 16
    arr = wavy(n)
    arr[np.random.default_rng(5).random(arr.shape) < 0.02] = np.nan
    vol = diaphane.Volume(arr, spacing=(2 / (n - 1),) * 3, origin=(-1, -1, -1))
    t = diaphane.TransferFunction.preset("viridis", vol.value_range, "ramp", 0.25)
    cam = diaphane.Camera.fit(vol, 30, 20)
    ray = diaphane.render(vol, cam, t, 64, 56, step=0.05, early_termination=None)
    proj = diaphane.render(vol, cam, t, 64, 56, renderer="projection", early_termination=None)
    near_the_ray_caster(proj, ray)
    assert proj.stats["cells"] < 6 * (n - 1) ** 3


def test_nan_values_make_their_cells_transparent():
    mesh = hex_block(5)
    f = mesh.point_data["f"].copy()
    f[np.argsort(np.linalg.norm(mesh.points - 0.5, axis=1))[:20]] = np.nan  # points near the centre
    m = diaphane.Mesh(mesh.points, dict(mesh.blocks), point_data={"f": f})
    assert np.isfinite(m.value_range).all()
    cam = CAMERAS["perspective"](m)
    img = diaphane.render(m, cam, tf(), 32, 24, early_termination=None, unit_distance=0.2)
    assert np.isfinite(img.rgba).all()
    tets, _ = m.tetrahedra()
    keep = np.isfinite(f[tets.astype(np.int64)]).all(axis=1)
    want = ref.render(m.points, tets[keep], np.nan_to_num(f), cam, tf(), 32, 24, 0.2)
    assert np.abs(img.rgba - want).max() <= TOL


def test_cell_data_render_per_cell():
    mesh = hex_block(4)
    cell_values = np.arange(mesh.n_cells, dtype=float) / mesh.n_cells
    m = diaphane.Mesh(mesh.points, dict(mesh.blocks), cell_data={"id": [cell_values]})
    assert m.fields == {"id": "cell"}
    cam = CAMERAS["orthographic"](m)
    img = diaphane.render(m, cam, tf(), 24, 18, method="mip")
    tets, parent = m.tetrahedra()
    want = ref.render(m.points, tets, cell_values[parent], cam, tf(), 24, 18, 0.2, method="mip", per_cell=True)
    hit = ~np.isnan(want)
    assert np.abs(img.scalar[hit] - want[hit]).max() < 1e-6


def test_split_is_conforming_and_counts_bad_cells():
    mesh = hex_block(4)
    h = mesh.native()
    assert h.convex and h.overshared_faces == 0
    assert h.boundary_faces == 6 * 16 * 2  # every boundary quad cut in two, nothing inside
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [2, 2, 2], [3, 3, 3]], float)
    cells = {"tetra": np.array([[0, 1, 2, 3], [0, 2, 1, 4], [0, 1, 2, 3], [4, 5, 6, 3]])}  # inverted, degenerate
    m = diaphane.Mesh(pts, cells, point_data={"f": pts[:, 0]})
    with pytest.warns(DataWarning, match="skipped 1 degenerate and 1 inverted cells of 4"):
        tets, parent = m.tetrahedra()
    assert sorted(parent.tolist()) == [0, 2]


def write(tmp_path, name, points, cells, **data):
    meshio = pytest.importorskip("meshio", reason="meshio reads and writes mesh files (pip install meshio)")
    p = str(tmp_path / name)
    meshio.write(p, meshio.Mesh(points, cells, **data))
    return p


def test_bad_inputs_each_have_one_line(tmp_path):
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    tri = write(tmp_path, "tri.vtu", pts, [("triangle", np.array([[0, 1, 2]]))])
    with pytest.raises(DataError, match=r"tri.vtu: no 3D cells \(found: triangle x1\)"):
        diaphane.open_mesh(tri)
    ok = write(tmp_path, "tet.vtu", pts, [("tetra", np.array([[0, 1, 2, 3]]))], point_data={"p": pts[:, 0]},
               cell_data={"rank": [np.array([1.0])]})
    with pytest.raises(DataError, match=r"no field 'q'; fields: p \(point\), rank \(cell\)"):
        diaphane.open_mesh(ok, field="q")
    bad = pts.copy()
    bad[2, 1] = np.nan
    nan = write(tmp_path, "nan.vtu", bad, [("tetra", np.array([[0, 1, 2, 3]]))])
    with pytest.raises(DataError, match=r"1 points are not finite \(first: point 2"):
        diaphane.open_mesh(nan)
    with pytest.raises(DataError, match="refers to point"):
        diaphane.Mesh(pts, {"tetra": [[0, 1, 2, 9]]})
    with pytest.raises(DataError, match="no such file"):
        diaphane.open_mesh(tmp_path / "missing.vtu")
    garbage = tmp_path / "garbage.vtu"
    garbage.write_text("not a mesh")
    with pytest.raises(DataError, match="garbage.vtu: cannot read as a mesh"):
        diaphane.open_mesh(garbage)
    m = diaphane.open_mesh(ok, field="rank")
    assert m.field == "rank" and m.value_range == (1.0, 1.0)
    with pytest.raises(SceneError, match="shading is not available"):
        diaphane.render(m, shading=True)


def test_cli_renders_and_describes_a_mesh(tmp_path):
    mesh = holed_block(5)
    path = write(tmp_path, "block.vtu", mesh.points, mesh.blocks,
                 point_data={"p": mesh.point_data["f"], "v": np.stack([mesh.points[:, 0]] * 3, 1)})
    exe = [sys.executable, "-m", "diaphane"]
    out = str(tmp_path / "out.png")
    r = subprocess.run(exe + ["render", path, "--field", "p", "-o", out, "--size", "64x48", "--unit-distance", "0.1"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert os.path.getsize(out) > 100
    r = subprocess.run(exe + ["info", path], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "hexahedron" in r.stdout and "p (point" in r.stdout and "v (point, 3 components" in r.stdout
    r = subprocess.run(exe + ["render", path, "--field", "nope", "-o", out], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "no field 'nope'; fields: p (point), v (point)" in r.stderr


GEO = """
SetFactory("OpenCASCADE");
Box(1) = {0, 0, 0, 1, 1, 1};
Cylinder(2) = {0.5, -0.1, 0.5, 0, 1.2, 0, 0.22};
BooleanDifference(3) = { Volume{1}; Delete; }{ Volume{2}; Delete; };
Mesh.CharacteristicLengthMax = 0.2;
Mesh.CharacteristicLengthMin = 0.2;
"""


@pytest.mark.skipif(shutil.which("gmsh") is None, reason="gmsh is not installed (apt-get install gmsh)")
def test_a_gmsh_mesh_with_a_hole(tmp_path):
    geo = tmp_path / "holed.geo"
    geo.write_text(GEO)
    msh = tmp_path / "holed.msh"
    r = subprocess.run(["gmsh", "-3", str(geo), "-o", str(msh), "-format", "msh22"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    meshio = pytest.importorskip("meshio", reason="meshio reads the mesh files (pip install meshio)")
    raw = meshio.read(str(msh))
    vtu = write(tmp_path, "holed.vtu", raw.points, [(b.type, b.data) for b in raw.cells if b.type == "tetra"],
                point_data={"T": field(raw.points)})
    mesh = diaphane.open_mesh(vtu)
    assert 500 < mesh.n_cells < 20000 and not mesh.native().convex
    cam = diaphane.Camera.fit(mesh, 10, 15, projection="orthographic")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        img = diaphane.render(mesh, cam, tf(), 28, 24, early_termination=None, unit_distance=0.2)
    tets, _ = mesh.tetrahedra()
    want = ref.render(mesh.points, tets, mesh.point_data["T"], cam, tf(), 28, 24, 0.2)
    assert np.abs(img.rgba - want).max() <= TOL
    assert img.stats["gap_edges"] > 0
    assert np.array_equal(img.rgba, diaphane.render(mesh, cam, tf(), 28, 24, early_termination=None,
                                                    unit_distance=0.2, threads=1).rgba)


def test_sort_first_renders_a_replicated_mesh_bit_for_bit():
    """Meshes go through the drivers like volumes: sort-first strips and tiles at
    N = 2, 3, 4 give the one-process image exactly."""
    from diaphane.drivers import open_driver
    from diaphane.transport import run_threads
    mesh = holed_block(6)
    cam = diaphane.Camera.fit(mesh, -60, 30)
    scenes = [diaphane.Scene(cam.orbit(a, 0), tf(), 40, 30, unit_distance=0.2) for a in (0, 50)]
    refs = [diaphane.render(mesh, scene=s) for s in scenes]
    for n in (2, 3, 4):
        for division in ("strips", "tiles"):
            def body(comm):
                with open_driver(comm, mesh, "sort-first", division=division, tile=(16, 12)) as d:
                    return d.frames(scenes)
            images = run_threads(n, body)[0]
            for img, want in zip(images, refs):
                assert np.array_equal(img.rgba, want.rgba), (n, division)
    with pytest.raises(diaphane.DiaphaneError, match="sort-last splits a voxel grid"):
        run_threads(2, lambda c: open_driver(c, mesh, "sort-last"))


def test_serve_shows_a_mesh(tmp_path):
    """The viewer serves a mesh as it serves a volume (one driver behind it)."""
    websockets = pytest.importorskip("websockets", reason="pip install websockets for the protocol tests")
    pytest.importorskip("aiohttp", reason="pip install aiohttp to run the server")
    import asyncio
    import json
    import threading

    from diaphane.drivers import open_driver
    from diaphane.transport import SelfComm
    from diaphane.view import protocol
    from diaphane.view.server import Server
    from diaphane.view.state import domain_info, initial_state
    mesh = l_block(6)
    driver = open_driver(SelfComm(), mesh)
    state = initial_state(driver.domain, (48, 40))
    srv = Server(driver, state, domain_info(driver.domain), port=0, token="t")
    ready = threading.Event()
    th = threading.Thread(target=lambda: asyncio.run(srv.run(ready, announce=lambda m: None)), daemon=True)
    th.start()
    assert ready.wait(10)

    async def body():
        async with websockets.connect(f"ws://127.0.0.1:{srv.port}/ws?token=t", max_size=None) as ws:
            json.loads(await ws.recv())
            await ws.send(json.dumps({"type": "settings", "codec": "raw", "seq": 1}))
            while True:
                m = await asyncio.wait_for(ws.recv(), 30)
                if isinstance(m, bytes):
                    f = protocol.unpack_frame(m)
                    if f["seq"] >= 1 and f["level"] == 1:
                        return f

    try:
        f = asyncio.run(body())
    finally:
        srv.stop.set()
        th.join(10)
    st = srv.state
    ref = diaphane.render(mesh, scene=st.scene).to_uint8(st.background)
    assert np.array_equal(np.frombuffer(f["payload"], np.uint8).reshape(40, 48, 3), ref)


def test_a_series_of_meshes_renders_by_processor_groups(tmp_path):
    """One file per step, rendered by 2 groups of 2 ranks (sort-first inside), each
    frame the one-process render of its step; and `animate` on the glob."""
    from diaphane.drivers import open_driver
    from diaphane.mesh.series import open_mesh_series
    from diaphane.transport import run_threads
    base = l_block(5)
    steps = []
    for t in range(4):
        f = field(base.points + [0.15 * t, 0, 0]).astype(np.float32)
        steps.append(write(tmp_path, f"m_{t}.vtu", base.points, [("hexahedron", base.blocks[0][1])],
                           point_data={"f": f}))
    ser = open_mesh_series(str(tmp_path / "m_*.vtu"))
    assert ser.n_steps == 4 and ser.field == "f"
    cam = diaphane.Camera.fit(ser.domain, -60, 30)
    scenes = [diaphane.Scene(cam, tf(), 32, 24, unit_distance=0.2, time_step=t) for t in (2, 0, 3, 1)]

    def body(comm):
        with open_driver(comm, ser, "groups", groups=2, inner="sort-first") as d:
            return d.frames(scenes)

    images = run_threads(4, body)[0]
    for s, img in zip(scenes, images):
        ref = diaphane.render(diaphane.open_mesh(steps[s.time_step]), scene=s)
        assert np.array_equal(img.rgba, ref.rgba), s.time_step
    out = tmp_path / "frames"
    r = subprocess.run([sys.executable, "-m", "diaphane", "animate", str(tmp_path / "m_*.vtu"), "-o", str(out),
                        "--size", "32x24", "--ranks", "2", "--groups", "2", "--parallel", "sort-first", "-q"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert sorted(os.listdir(out)) == [f"frame_{t:05d}.png" for t in range(4)]


def test_the_default_unit_distance_is_the_median_edge_length():
    # DESIGN §6: a mesh's opacity reference length defaults to the median length
    # of its tetrahedra's edges; renderer="projection" on a volume uses
    # min(spacing), as the ray caster does
    mesh = l_block(6)
    tets = mesh.tetrahedra()[0].astype(np.int64)
    p = mesh.points[tets]
    edges = [np.linalg.norm(p[:, j] - p[:, i], axis=1) for i in range(4) for j in range(i + 1, 4)]
    m = float(np.median(np.concatenate(edges)))
    cam = CAMERAS["perspective"](mesh)
    default = diaphane.render(mesh, cam, tf(), 40, 32)
    assert default.stats["unit_distance"] == pytest.approx(m, rel=1e-12)
    assert np.array_equal(default.rgba, diaphane.render(mesh, cam, tf(), 40, 32, unit_distance=m).rgba)
    assert np.abs(default.rgba - diaphane.render(mesh, cam, tf(), 40, 32, unit_distance=2 * m).rgba).max() > 0.01
    vol = diaphane.Volume(wavy(12), spacing=(0.1, 0.12, 0.09))
    t = diaphane.TransferFunction.preset("viridis", vol.value_range, "ramp", 0.25)
    proj = diaphane.render(vol, diaphane.Camera.fit(vol, 30, 20), t, 24, 20, renderer="projection")
    assert proj.stats["unit_distance"] == 0.09

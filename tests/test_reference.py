"""diaphane's ray caster against the independent numpy reference (tests/reference.py).

Every method in ``diaphane.method_names()``, perspective and orthographic cameras,
shading on and off, several dtypes, a non-square image, a non-cubic volume with
anisotropic spacing and a non-zero origin, early termination off and on, the eye inside
the volume, NaN voxels, an axis-aligned view whose rays lie exactly in the domain's
faces, and mutants of the reference that the tolerance must catch.

Tolerance (why these numbers)
-----------------------------
The renderer interpolates, looks up and accumulates in float32; the reference does
everything in float64 (its own rounding, ~1e-16, is negligible). float32 has a relative
rounding unit of 6e-8. Per sample the renderer's value goes through ~7 lerps (trilinear)
and the table lookup, i.e. a few units of 6e-8 relative; colour and opacity are slopes of
order 1 to 10 per domain span, so each sample's (c, a) is off by ~1e-7 to 1e-6. Along a
ray of N ≤ ~100 samples, front-to-back accumulation adds roughly three roundings per
sample; even if every error had the same sign the total stays below
N * 3 * 6e-8 ≈ 2e-5, and with random signs it is ~sqrt(N) times that, ~2e-6. Measured:
~3e-7 max, ~1e-8 mean. So we assert

* RGBA: max |diaphane - reference| <= 2e-5 (the worst-case bound above, ~70x the
  measured error) and mean |difference| <= 1e-6 (a systematic bias, which is what a
  real convention bug gives, shows in the mean long before it shows in the max);
* scalars (mip / minip / average): |difference| <= 1e-5 * max|data| (float32 holds a
  value to 6e-8 relative; the average's float32 sum over N samples loses at most
  ~N * 6e-8 relative), and NaN exactly where the reference's rays took no sample.

Typical convention bugs are far above this: half a lattice step, a cell-centred grid,
a missing opacity correction, a nearest-entry or 1023-vs-1024 table, an open far face,
one-sided diffuse shading or terminating a sample early give errors of 1e-3 to 1e-1
(see ``test_mutant_is_caught``, which asserts exactly that).

Comparisons are only as exact as the scene is well-conditioned, so each test also
asserts, from the reference's diagnostics, that no lattice point lies within 1e-9 voxel
of a face of the domain (where the last bit of ``p`` would decide ownership) unless that
is the point of the test (``test_knife_edge_axis_aligned``, where all the arithmetic is
exact in binary), and pixels whose early-termination decision falls within 1e-5 of the
threshold are left out (a float32 accumulator may decide either way) and counted.

On a failure, actual / expected / difference PNGs are written under pytest's tmp_path
and the assertion message names the folder.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

import diaphane
import diaphane._native as native

sys.path.insert(0, str(Path(__file__).resolve().parent))
import reference as ref  # noqa: E402

# ------------------------------------------------------------------- tolerances

RGBA_MAX_ATOL = 2e-5      # see the module docstring
RGBA_MEAN_ATOL = 1e-6
SCALAR_RTOL = 1e-5        # times max |data|
ET_EPS = 1e-5             # early-termination decisions closer than this are ambiguous
MUTANT_MIN_DIFF = 10 * RGBA_MAX_ATOL   # a mutant must miss by at least 10x the max tolerance

# ------------------------------------------------------------------- scenes

SHAPE_ZYX = (9, 11, 13)               # nx=13, ny=11, nz=9: non-cubic
SPACING = (0.8, 1.1, 1.4)             # anisotropic
ORIGIN = (-3.0, 2.0, 5.0)             # non-zero
WIDTH, HEIGHT = 31, 23                # non-square, odd
DTYPES = ["uint8", "float32", "int16", "uint16"]


def smooth_field(shape_zyx=SHAPE_ZYX, seed=0) -> np.ndarray:
    """A smooth analytic field plus a little noise, scaled to [0, 1] (float64)."""
    rng = np.random.default_rng(seed)
    nz, ny, nx = shape_zyx
    z, y, x = np.meshgrid(np.linspace(-1, 1, nz), np.linspace(-1, 1, ny), np.linspace(-1, 1, nx),
                          indexing="ij")
    f = (np.exp(-(x ** 2 + 1.5 * (y - 0.2) ** 2 + 2 * z ** 2))
         + 0.3 * np.sin(3 * x + 2 * z) * np.cos(2 * y)
         + 0.2 * x * y
         + 0.05 * rng.standard_normal(x.shape))
    return (f - f.min()) / (f.max() - f.min())


def as_dtype(f: np.ndarray, dtype: str) -> np.ndarray:
    if dtype == "uint8":
        return np.round(f * 255).astype(np.uint8)
    if dtype == "uint16":
        return np.round(100 + f * 4000).astype(np.uint16)
    if dtype == "int16":
        return np.round(-1500 + f * 4200).astype(np.int16)
    if dtype == "float32":
        return (-1.2 + 3.7 * f).astype(np.float32)
    raise ValueError(dtype)


@dataclass
class TF:
    colors: list
    opacities: list
    domain: tuple

    def diaphane(self):
        return diaphane.TransferFunction(colors=self.colors, opacities=self.opacities, domain=self.domain)

    def reference(self):
        return ref.RefTransferFunction(self.colors, self.opacities, self.domain)


def make_tf(array: np.ndarray, opaque: bool = False) -> TF:
    """Colour variation and partial opacity over the data's range; the domain is a
    little narrower than the data so the lookup's clamping is exercised."""
    lo, hi = float(np.nanmin(array)), float(np.nanmax(array))
    span = hi - lo
    v = lambda q: lo + q * span  # noqa: E731
    colors = [(v(0.0), 0.10, 0.20, 0.90), (v(0.30), 0.20, 0.90, 0.30),
              (v(0.65), 0.95, 0.60, 0.10), (v(1.0), 1.00, 0.10, 0.20)]
    if opaque:
        opacities = [(v(0.0), 0.0), (v(0.2), 0.1), (v(0.5), 0.7), (v(0.8), 0.5), (v(1.0), 0.95)]
    else:
        opacities = [(v(0.0), 0.0), (v(0.25), 0.03), (v(0.55), 0.25), (v(0.8), 0.1), (v(1.0), 0.6)]
    return TF(colors, opacities, (v(0.03), v(0.98)))


@dataclass
class Cam:
    position: tuple
    focal_point: tuple
    view_up: tuple
    projection: str = "perspective"
    fov: float = 35.0
    view_height: float | None = None

    def diaphane(self):
        if self.projection == "perspective":
            return diaphane.Camera(self.position, self.focal_point, self.view_up, fov=self.fov)
        return diaphane.Camera(self.position, self.focal_point, self.view_up,
                               projection="orthographic", view_height=self.view_height)

    def reference(self):
        return ref.RefCamera(self.position, self.focal_point, self.view_up, fov=self.fov,
                             projection=self.projection, view_height=self.view_height)


def domain_box(shape_zyx=SHAPE_ZYX, spacing=SPACING, origin=ORIGIN):
    dims = np.array(shape_zyx[::-1])
    lo = np.array(origin, float)
    return lo, lo + (dims - 1) * np.array(spacing, float)


def oblique_camera(projection: str) -> Cam:
    """A generic view: no axis alignment, the focal point off the centre, a tilted up."""
    lo, hi = domain_box()
    focal = (lo + hi) / 2 + np.array([0.3, -0.2, 0.15])
    position = focal + np.array([17.0, -20.0, 9.5])
    return Cam(tuple(position), tuple(focal), (0.1, 0.2, 1.0), projection,
               fov=35.0, view_height=17.0)


def method_variants():
    """(method, shading) for every registered method; shading only matters to composite."""
    out = []
    for m in diaphane.method_names():
        for shading in ((False, True) if m == "composite" else (False,)):
            out.append(pytest.param(m, shading, id=f"{m}-{'shaded' if shading else 'flat'}"))
    return out


# ------------------------------------------------------------------- rendering both


def render_both(array, cam: Cam, tf: TF, *, method="composite", shading=False, step=0.5,
                early_termination=None, width=WIDTH, height=HEIGHT, spacing=SPACING,
                origin=ORIGIN, volume=None):
    if method not in ref.METHODS:
        pytest.fail(f"diaphane registers method {method!r}, which the reference renderer "
                    f"does not implement: extend tests/reference.py")
    vol = volume if volume is not None else diaphane.Volume(array, spacing=spacing, origin=origin)
    img = diaphane.render(vol, cam.diaphane(), tf.diaphane(), width, height, step=step,
                          method=method, shading=shading, early_termination=early_termination)
    if isinstance(shading, diaphane.Shading):
        ref_shading = ref.RefShading(shading.ambient, shading.diffuse, shading.specular, shading.shininess)
    else:
        ref_shading = bool(shading)
    expected = ref.render(array, spacing, origin, cam.reference(), tf.reference(), width, height,
                          step=step, method=method, shading=ref_shading,
                          early_termination=early_termination, threshold_eps=ET_EPS)
    return img, expected


def _to_rgb8(rgba) -> np.ndarray:
    """Premultiplied RGBA over black → uint8 RGB (the documented 8-bit rule)."""
    return np.round(np.clip(np.nan_to_num(np.asarray(rgba, np.float64)[..., :3]), 0, 1) * 255).astype(np.uint8)


def _gray8(a, lo, hi) -> np.ndarray:
    a = np.nan_to_num((np.asarray(a, np.float64) - lo) / ((hi - lo) or 1.0))
    g = np.round(np.clip(a, 0, 1) * 255).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=-1)


def write_failure_images(folder: Path, img, expected: ref.RefResult) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    diff = np.abs(np.asarray(img.rgba, np.float64) - expected.rgba).max(axis=-1)
    files = {
        "actual.png": _to_rgb8(img.rgba),
        "expected.png": _to_rgb8(expected.rgba),
        # the difference, scaled so that the largest one is white
        "diff.png": _gray8(diff, 0.0, max(float(np.nanmax(diff)), 1e-30)),
        "alpha_actual.png": _gray8(img.rgba[..., 3], 0, 1),
        "alpha_expected.png": _gray8(expected.rgba[..., 3], 0, 1),
    }
    if img.scalar is not None and expected.scalar is not None:
        lo, hi = np.nanmin(expected.scalar), np.nanmax(expected.scalar)
        files["scalar_actual.png"] = _gray8(img.scalar, lo, hi)
        files["scalar_expected.png"] = _gray8(expected.scalar, lo, hi)
    for name, pixels in files.items():
        (folder / name).write_bytes(native.encode_png(np.ascontiguousarray(pixels)))
    np.savez(folder / "arrays.npz", actual=img.rgba, expected=expected.rgba,
             actual_scalar=img.scalar if img.scalar is not None else np.array([]),
             expected_scalar=expected.scalar if expected.scalar is not None else np.array([]))
    return folder


def difference(img, expected: ref.RefResult, mask=None):
    """(max, mean) of |rgba difference| over the pixels in ``mask`` (all by default)."""
    d = np.abs(np.asarray(img.rgba, np.float64) - expected.rgba)
    if mask is not None:
        d = d[mask]
    if d.size == 0:
        return 0.0, 0.0
    return float(np.max(d)), float(np.mean(d))


def assert_matches(img, expected: ref.RefResult, tmp_path: Path, label: str, *, data=None,
                   mask=None, allow_boundary=False):
    """diaphane's image equals the reference's within the stated tolerances."""
    h, w = expected.rgba.shape[:2]
    problems = []
    if img.rgba.shape != (h, w, 4) or img.rgba.dtype != np.float32:
        problems.append(f"rgba is {img.rgba.dtype} {img.rgba.shape}, expected float32 {(h, w, 4)}")
    elif not np.all(np.isfinite(img.rgba)):
        problems.append(f"{np.count_nonzero(~np.isfinite(img.rgba))} non-finite rgba values")
    else:
        dmax, dmean = difference(img, expected, mask)
        if not (dmax <= RGBA_MAX_ATOL and dmean <= RGBA_MEAN_ATOL):
            d = np.abs(img.rgba - expected.rgba).max(axis=-1)
            if mask is not None:
                d = np.where(mask, d, 0)
            py, px = np.unravel_index(np.argmax(d), d.shape)
            problems.append(
                f"rgba max |diff| {dmax:.3g} (tol {RGBA_MAX_ATOL}), mean {dmean:.3g} (tol "
                f"{RGBA_MEAN_ATOL}); worst pixel (px={px}, py={py}): diaphane {img.rgba[py, px]}, "
                f"reference {expected.rgba[py, px]}; {np.count_nonzero(d > RGBA_MAX_ATOL)} pixels over")
    if expected.scalar is None:
        if img.scalar is not None:
            problems.append("composite image carries a scalar")
    elif img.scalar is None:
        problems.append("projection image has no scalar")
    else:
        miss_a, miss_e = np.isnan(img.scalar), np.isnan(expected.scalar)
        if not np.array_equal(miss_a, miss_e):
            problems.append(f"scalar NaN (no sample) pattern differs at "
                            f"{np.count_nonzero(miss_a != miss_e)} pixels")
        else:
            scale = float(np.nanmax(np.abs(data))) if data is not None else 1.0
            both = ~miss_e if mask is None else (~miss_e & mask)
            ds = np.abs(img.scalar[both] - expected.scalar[both])
            if ds.size and ds.max() > SCALAR_RTOL * scale:
                problems.append(f"scalar max |diff| {ds.max():.3g} > {SCALAR_RTOL} * {scale:g}")
    if not allow_boundary and expected.boundary_samples:
        problems.append(f"ill-conditioned scene: {expected.boundary_samples} lattice points within "
                        f"1e-9 voxel of a domain face")
    if problems:
        folder = write_failure_images(tmp_path / "reference_mismatch" / label, img, expected)
        pytest.fail(f"{label}: " + "; ".join(problems) + f"\n  images: {folder}", pytrace=False)


# ------------------------------------------------------------------- the matrix


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
@pytest.mark.parametrize("method,shading", method_variants())
def test_matches_reference(method, shading, projection, dtype, tmp_path):
    array = as_dtype(smooth_field(seed=1), dtype)
    cam = oblique_camera(projection)
    img, expected = render_both(array, cam, make_tf(array), method=method, shading=shading)
    # the scene must actually show something and miss somewhere
    coverage = float(np.mean(expected.rgba[..., 3] > 0))
    assert 0.3 < coverage < 0.98, coverage
    assert_matches(img, expected, tmp_path, f"{method}-{shading}-{projection}-{dtype}", data=array)


@pytest.mark.parametrize("threshold", [0.99, 0.8])
@pytest.mark.parametrize("shading", [False, True], ids=["flat", "shaded"])
@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
@pytest.mark.parametrize("dtype", ["uint8", "float32"])
def test_early_termination(dtype, projection, shading, threshold, tmp_path):
    array = as_dtype(smooth_field(seed=2), dtype)
    cam = oblique_camera(projection)
    tf = make_tf(array, opaque=True)
    img, expected = render_both(array, cam, tf, shading=shading, early_termination=threshold)
    # termination must really happen in this scene: it changes the reference image
    _, exact = render_both(array, cam, tf, shading=shading, early_termination=None)
    assert np.abs(expected.rgba - exact.rgba).max() > 1e-3
    assert np.mean(expected.rgba[..., 3] >= threshold) > 0.1
    # rays whose decision is within ET_EPS of the threshold may legitimately go either way
    ambiguous = expected.et_ambiguous
    assert ambiguous.mean() < 0.02, f"{ambiguous.sum()} ambiguous pixels"
    assert_matches(img, expected, tmp_path, f"et{threshold}-{shading}-{projection}-{dtype}",
                   data=array, mask=~ambiguous)


@pytest.mark.parametrize("step", [0.25, 0.37, 1.0])
@pytest.mark.parametrize("method", ["composite", "average"])
def test_other_steps(method, step, tmp_path):
    """Other lattice steps (and so other opacity corrections)."""
    array = as_dtype(smooth_field(seed=3), "float32")
    img, expected = render_both(array, oblique_camera("perspective"), make_tf(array),
                                method=method, step=step)
    assert_matches(img, expected, tmp_path, f"step{step}-{method}", data=array)


@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_custom_shading_coefficients(projection, tmp_path):
    array = as_dtype(smooth_field(seed=4), "uint8")
    s = diaphane.Shading(ambient=0.1, diffuse=0.5, specular=0.6, shininess=7.0)
    img, expected = render_both(array, oblique_camera(projection), make_tf(array), shading=s)
    assert_matches(img, expected, tmp_path, f"custom-shading-{projection}", data=array)


def test_shading_true_means_the_documented_defaults():
    d = diaphane.Shading()
    assert (d.ambient, d.diffuse, d.specular, d.shininess) == (0.2, 0.7, 0.3, 20.0)
    r = ref.RefShading()
    assert (r.ambient, r.diffuse, r.specular, r.shininess) == (0.2, 0.7, 0.3, 20.0)


@pytest.mark.parametrize("method", [m for m in diaphane.method_names() if m != "composite"])
def test_projections_ignore_shading_and_early_termination(method):
    array = as_dtype(smooth_field(seed=5), "uint8")
    vol = diaphane.Volume(array, spacing=SPACING, origin=ORIGIN)
    cam, tf = oblique_camera("perspective").diaphane(), make_tf(array).diaphane()
    base = diaphane.render(vol, cam, tf, WIDTH, HEIGHT, method=method, shading=False, early_termination=None)
    other = diaphane.render(vol, cam, tf, WIDTH, HEIGHT, method=method, shading=True, early_termination=0.5)
    np.testing.assert_array_equal(base.rgba, other.rgba)
    np.testing.assert_array_equal(base.scalar, other.scalar)


# ------------------------------------------------------------------- special cameras


@pytest.mark.parametrize("method,shading", method_variants())
def test_eye_inside_volume(method, shading, tmp_path):
    array = as_dtype(smooth_field(seed=6), "float32")
    lo, hi = domain_box()
    eye = lo + (hi - lo) * np.array([0.37, 0.42, 0.55])
    cam = Cam(tuple(eye), tuple(eye + np.array([0.6, 1.0, -0.25])), (0.05, -0.1, 1.0), fov=70.0)
    img, expected = render_both(array, cam, make_tf(array), method=method, shading=shading)
    # every ray starts inside, so every pixel takes samples (from k = 0 at the eye)
    assert np.all(expected.hits > 0)
    assert_matches(img, expected, tmp_path, f"eye-inside-{method}-{shading}", data=array)


def knife_edge_scene():
    """An orthographic view along +y whose arithmetic is exact in binary: pixel columns
    and rows land exactly on the domain's x and z faces, and lattice points exactly on
    its y faces (near and far). Ownership is decided on the faces themselves."""
    shape = (5, 7, 9)                  # nx=9, ny=7, nz=5
    spacing = (1.0, 0.75, 0.5)         # dt = 0.5 * 0.5 = 0.25
    origin = (-2.0, 1.0, 0.5)          # x in [-2, 6], y in [1, 5.5], z in [0.5, 2.5]
    # W=16, H=8, view_height=8: half_h=4, half_w=8; ray x = 2.5 + (2px-15)/2 = px - 5,
    # ray z = 1 + (7-2py)/2 = 4.5 - py; y = -9 + k/4 hits 1 (k=40) and 5.5 (k=58)
    cam = Cam((2.5, -9.0, 1.0), (2.5, 3.0, 1.0), (0.0, 0.0, 1.0), "orthographic", view_height=8.0)
    return shape, spacing, origin, cam, 16, 8


@pytest.mark.parametrize("method,shading", method_variants())
def test_knife_edge_axis_aligned(method, shading, tmp_path):
    shape, spacing, origin, cam, w, h = knife_edge_scene()
    array = as_dtype(smooth_field(shape, seed=7), "uint8")
    img, expected = render_both(array, cam, make_tf(array), method=method, shading=shading,
                                width=w, height=h, spacing=spacing, origin=origin)
    assert expected.boundary_samples > 0          # the faces really are sampled
    # the columns px=3 and px=11 lie in the x faces, rows py=2 and py=4 in the z faces:
    # the closed domain keeps them (they take samples), px=2, 12 and py=1, 5 miss
    assert np.all(expected.hits[2:5, 3:12] > 0)
    assert np.all(expected.hits[:, [2, 12]] == 0) and np.all(expected.hits[[1, 5], :] == 0)
    assert_matches(img, expected, tmp_path, f"knife-edge-{method}-{shading}", data=array,
                   allow_boundary=True)


# ------------------------------------------------------------------- NaN voxels


_KEEP_ALIVE: list = []


def nan_volume():
    array = as_dtype(smooth_field(seed=8), "float32")
    rng = np.random.default_rng(8)
    array[rng.random(array.shape) < 0.02] = np.nan      # scattered
    array[:, :, :3] = np.nan                            # a slab: some rays sample only NaN
    return array


@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
@pytest.mark.parametrize("method,shading", method_variants())
def test_nan_voxels(method, shading, projection, tmp_path):
    """NaN voxels are transparent: samples with a NaN corner are skipped, rgba is never
    NaN, projections whose rays sampled nothing but NaN are transparent with scalar NaN.

    With shading, a sample can have 8 finite corners and a NaN voxel in its gradient
    stencil; the spec does not say what happens then. The reference leaves such a sample
    unshaded (like a zero gradient), which is what diaphane does (spec gap, reported).
    """
    array = nan_volume()
    vol = diaphane.Volume(array, spacing=SPACING, origin=ORIGIN)
    # diaphane warns about NaN once per Volume but remembers the volumes it warned about
    # by id(): a new Volume that reuses a dead one's id gets no warning (see
    # test_nan_warning_for_every_new_volume). Keeping the volumes alive keeps ids unique.
    _KEEP_ALIVE.append(vol)
    cam = oblique_camera(projection)
    if projection == "orthographic":
        # nearly along +y, so that rays near x(0) stay inside the NaN slab all the way
        lo, hi = domain_box()
        c = (lo + hi) / 2
        cam = Cam(tuple(c + np.array([-1.0, -25.0, 3.0])), tuple(c), (0.0, 0.05, 1.0),
                  "orthographic", view_height=16.0)
    with pytest.warns(UserWarning, match="NaN"):
        img, expected = render_both(array, cam, make_tf(array), method=method, shading=shading,
                                    volume=vol)
    assert np.all(np.isfinite(img.rgba))
    if projection == "orthographic":
        # precondition: some rays cross the domain yet take no sample (only NaN there)
        clean = ref.render(np.nan_to_num(array), SPACING, ORIGIN, cam.reference(),
                           make_tf(array).reference(), WIDTH, HEIGHT, method=method)
        assert np.count_nonzero((clean.hits > 0) & (expected.hits == 0)) >= 5
    assert_matches(img, expected, tmp_path, f"nan-{method}-{shading}-{projection}", data=array)


def test_nan_warning_for_every_new_volume():
    """Every new Volume with NaN voxels is warned about once, even when it reuses
    the id() of a collected one."""
    import gc
    tf = diaphane.TransferFunction(colors=[(0, 1, 0, 0), (2, 0, 0, 1)], opacities=[(0, 0.5), (2, 0.5)])
    cam = diaphane.Camera((6, -20, 4), (6, 5, 4))
    for _ in range(40):
        a = np.ones((9, 11, 13), np.float32)
        a[1, 1, 1] = np.nan
        with pytest.warns(UserWarning, match="NaN"):
            diaphane.render(diaphane.Volume(a), cam, tf, 4, 4)
        gc.collect()


# ------------------------------------------------------------------- the table


@pytest.mark.parametrize("step", [0.5, 0.37, 1.0])
def test_baked_table_matches(step):
    """The 1024-entry table (a diagnostic for the image tests: a table error shows here
    first). Uses diaphane._native.bake_table, the only table the renderer exposes."""
    array = as_dtype(smooth_field(seed=9), "int16")
    tf = make_tf(array)
    got = np.asarray(native.bake_table(tf.diaphane().native(), step), np.float64)
    want = ref.bake_table(tf.reference(), step)
    assert got.shape == (ref.TABLE_SIZE, 4)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)


# ------------------------------------------------------------------- the tests can fail


def _shift_lattice(monkeypatch, dt):
    orig = ref.camera_rays

    def shifted(cam, w, h):
        s, d = orig(cam, w, h)
        return s + 0.5 * dt * d, d
    monkeypatch.setattr(ref, "camera_rays", shifted)


def _no_opacity_correction(monkeypatch, dt):
    orig = ref.bake_table
    monkeypatch.setattr(ref, "bake_table", lambda tf, step: orig(tf, 1.0))


def _nearest_lookup(monkeypatch, dt):
    def nearest(table, domain, v):
        vmin, vmax = domain
        x = np.clip((np.asarray(v) - vmin) * 1023 / (vmax - vmin), 0, 1023)
        return table[np.round(x).astype(int)]
    monkeypatch.setattr(ref, "lookup", nearest)


def _table_over_1024(monkeypatch, dt):
    orig_interp = np.interp

    def bake(tf, step):
        vmin, vmax = tf.domain
        v = vmin + np.arange(1024) * (vmax - vmin) / 1024          # wrong: / 1024
        table = np.empty((1024, 4))
        cols, ops = np.asarray(tf.colors, float), np.asarray(tf.opacities, float)
        for ch in range(3):
            table[:, ch] = orig_interp(v, cols[:, 0], cols[:, 1 + ch])
        table[:, 3] = 1 - (1 - orig_interp(v, ops[:, 0], ops[:, 1])) ** step
        return table
    monkeypatch.setattr(ref, "bake_table", bake)


def _open_far_face(monkeypatch, dt):
    monkeypatch.setattr(ref, "owned", lambda p, lo, hi: np.all((p >= lo) & (p < hi), axis=-1))


def _one_sided_diffuse(monkeypatch, dt):
    def shade(color, grad, direction, s):
        norm = np.linalg.norm(grad, axis=-1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            d = np.clip(np.sum(grad / norm * -direction, axis=-1), 0, 1)[:, None]   # wrong: no abs
        out = np.minimum(color * (s.ambient + s.diffuse * d) + s.specular * d ** s.shininess, 1)
        return np.where(np.isfinite(out) & (norm > 0), out, color)
    monkeypatch.setattr(ref, "shade", shade)


def _terminate_before(monkeypatch, dt):
    def comp(rgba_s, T, eps=1e-5):
        n, K = rgba_s.shape[:2]
        C, A = np.zeros((n, 3)), np.zeros(n)
        active = np.ones(n, bool)
        for k in range(K):
            a = rgba_s[:, k, 3]
            w = (1 - A) * a
            stop = active & (A + w >= T)           # wrong: drops the sample that crosses T
            active &= ~stop
            w = np.where(active, w, 0.0)
            C += w[:, None] * rgba_s[:, k, :3]
            A += w
        return np.concatenate([C, A[:, None]], axis=1), np.zeros(n, bool)
    monkeypatch.setattr(ref, "composite_front_to_back", comp)


def _cell_centred(monkeypatch, dt):
    orig = ref.render
    monkeypatch.setattr(ref, "render", lambda a, sp, o, *args, **kw:
                        orig(a, sp, tuple(np.add(o, 0.5 * np.asarray(sp))), *args, **kw))


def _rows_bottom_up(monkeypatch, dt):
    orig = ref.camera_rays
    monkeypatch.setattr(ref, "camera_rays", lambda cam, w, h: tuple(x[::-1] for x in orig(cam, w, h)))


MUTANTS = {
    # name: (mutation, scene)
    "lattice-half-step": (_shift_lattice, "ortho"),
    "cell-centred-grid": (_cell_centred, "persp"),
    "no-opacity-correction": (_no_opacity_correction, "persp"),
    "nearest-table-entry": (_nearest_lookup, "persp"),
    "table-over-1024": (_table_over_1024, "persp"),
    "rows-bottom-up": (_rows_bottom_up, "persp"),
    "open-far-face": (_open_far_face, "knife"),
    "one-sided-diffuse": (_one_sided_diffuse, "shaded"),
    "terminate-before-crossing": (_terminate_before, "et"),
}


@pytest.mark.parametrize("name", list(MUTANTS))
def test_mutant_is_caught(name, monkeypatch, tmp_path):
    """A reference with one typical convention bug must disagree with diaphane by far
    more than the tolerance, and assert_matches must fail on it; the unmutated
    reference agrees in the same scene."""
    mutate, scene = MUTANTS[name]
    kw = {}
    if scene == "knife":
        shape, spacing, origin, cam, w, h = knife_edge_scene()
        array = as_dtype(smooth_field(shape, seed=10), "uint8")
        kw = dict(width=w, height=h, spacing=spacing, origin=origin)
        allow_boundary = True
    else:
        array = as_dtype(smooth_field(seed=10), "uint8")
        cam = oblique_camera("orthographic" if scene == "ortho" else "perspective")
        spacing, allow_boundary = SPACING, False
    tf = make_tf(array, opaque=scene in ("et", "knife"))
    if scene == "shaded":
        kw["shading"] = True
    if scene == "et":
        kw["early_termination"] = 0.9
    step = 0.5
    dt = step * min(spacing)

    img, good = render_both(array, cam, tf, step=step, **kw)
    mask = ~good.et_ambiguous
    assert_matches(img, good, tmp_path / "good", name, data=array, mask=mask,
                   allow_boundary=allow_boundary)

    with monkeypatch.context() as m:
        mutate(m, dt)
        _, bad = render_both(array, cam, tf, step=step, **kw)
    dmax, dmean = difference(img, bad, mask)
    print(f"mutant {name}: max |diff| {dmax:.3g}, mean {dmean:.3g}")
    assert dmax > MUTANT_MIN_DIFF, f"mutant {name} differs by only {dmax:.3g}"
    with pytest.raises(pytest.fail.Exception):
        assert_matches(img, bad, tmp_path / "bad", name, data=array, mask=mask,
                       allow_boundary=allow_boundary)


@pytest.mark.parametrize("threshold", [0.875, 0.75])
def test_early_termination_is_inclusive(threshold, tmp_path):
    """An exact case: value 0 everywhere, opacity 0.5 at step 1, so every sample has
    a = T[0] = 0.5 exactly and A runs 0.5, 0.75, 0.875, 0.9375, ... exactly in float32.
    "Stop after the first sample that makes A >= T" leaves A == T exactly on every ray
    with enough samples (A > T would take one sample more)."""
    array = np.zeros((6, 6, 6), np.float32)
    tf = TF([(0.0, 0.2, 0.6, 1.0), (1.0, 1.0, 1.0, 1.0)], [(0.0, 0.5), (1.0, 0.5)], (0.0, 1.0))
    cam = Cam((2.4, -12.0, 2.6), (2.5, 2.5, 2.5), (0.0, 0.0, 1.0), "orthographic", view_height=4.0)
    img, expected = render_both(array, cam, tf, step=1.0, early_termination=threshold,
                                width=8, height=6, spacing=(1, 1, 1), origin=(0, 0, 0))
    long_rays = expected.hits >= 4
    assert long_rays.sum() > 10
    assert np.all(expected.rgba[..., 3][long_rays] == threshold)
    np.testing.assert_array_equal(img.rgba[..., 3][long_rays], np.float32(threshold))
    # every ray was decided exactly on the threshold, so the general comparison masks
    # nothing here: compare all pixels
    expected.et_ambiguous[:] = False
    assert_matches(img, expected, tmp_path, f"et-inclusive-{threshold}")


@pytest.mark.parametrize("shading", [False, True], ids=["flat", "shaded"])
@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_jitter_matches_reference(projection, shading, tmp_path, monkeypatch):
    """jitter=True moves the lattice of pixel (px, py) forward by j(px, py) dt
    with the hash of DESIGN §6 written out independently in the reference; a
    reference that swaps px and py, or scales by the step in voxels instead of
    dt (anisotropic spacing: dt = step * min(spacing) != step), misses by far."""
    array = as_dtype(smooth_field(seed=3), "float32")
    cam = oblique_camera(projection)
    tf = make_tf(array)
    step = 1.0
    vol = diaphane.Volume(array, spacing=SPACING, origin=ORIGIN)
    img = diaphane.render(vol, cam.diaphane(), tf.diaphane(), WIDTH, HEIGHT, step=step, shading=shading,
                          early_termination=None, jitter=True)

    def reference():
        return ref.render(array, SPACING, ORIGIN, cam.reference(), tf.reference(), WIDTH, HEIGHT, step=step,
                          shading=bool(shading), jitter=True)

    expected = reference()
    plain = ref.render(array, SPACING, ORIGIN, cam.reference(), tf.reference(), WIDTH, HEIGHT, step=step,
                       shading=bool(shading))
    assert np.abs(plain.rgba - expected.rgba).max() > MUTANT_MIN_DIFF, "jitter must change this scene"
    assert_matches(img, expected, tmp_path, f"jitter-{projection}-{shading}", data=array)
    offsets = ref.jitter_offsets
    for name, mutant in (("px and py swapped", lambda w, h: offsets(h, w).T),
                         ("scaled by the step", lambda w, h: offsets(w, h) * step / min(SPACING))):
        with monkeypatch.context() as m:
            m.setattr(ref, "jitter_offsets", mutant)
            bad = reference()
        assert np.abs(img.rgba - bad.rgba).max() > MUTANT_MIN_DIFF, name

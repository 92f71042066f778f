"""The public API: volumes, cameras, transfer functions, images, scenes and the
renderer's invariants (skipping, threads, instruction set and crop change nothing
they should not)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

import diaphane
from diaphane import _native
from diaphane.errors import DataError, SceneError
from diaphane.model.transfer import DEFAULT_MAX_OPACITY

from conftest import interrupted_run, smooth_field


def small_volume(dtype=np.float32, dims=(13, 11, 9)):
    return diaphane.Volume(smooth_field(dims, seed=5, dtype=dtype), spacing=(0.7, 1.0, 1.3), origin=(1, 2, 3))


# -- Volume -----------------------------------------------------------------------

@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.float32])
def test_volume_keeps_native_arrays_without_copy(dtype):
    a = smooth_field((6, 5, 4), dtype=dtype)
    vol = diaphane.Volume(a, spacing=(1, 2, 3), origin=(0.5, 0, -1))
    assert vol.array is a
    assert vol.dims == (6, 5, 4)
    assert vol.spacing == (1.0, 2.0, 3.0) and vol.origin == (0.5, 0.0, -1.0)
    assert vol.bounds == ((0.5, 0.0, -1.0), (5.5, 8.0, 8.0))


def test_volume_reads_strided_arrays_in_place():
    base = smooth_field((20, 16, 12))
    view = base[::2, 1:, ::3]  # not contiguous
    vol = diaphane.Volume(view)
    assert np.shares_memory(vol.array, base)
    tf = diaphane.TransferFunction.preset("viridis", vol.value_range)
    cam = diaphane.Camera.fit(vol)
    a = diaphane.render(vol, cam, tf, 24, 20)
    b = diaphane.render(diaphane.Volume(np.ascontiguousarray(view)), cam, tf, 24, 20)
    assert np.array_equal(a.rgba, b.rgba)


def test_volume_conversions_warn_and_bad_arrays_fail():
    with pytest.warns(UserWarning, match="float64"):
        v = diaphane.Volume(np.zeros((3, 3, 3)))
    assert v.dtype == np.float32
    with pytest.raises(DataError, match="3D"):
        diaphane.Volume(np.zeros((3, 3)))
    with pytest.raises(DataError, match="unsupported dtype"):
        diaphane.Volume(np.zeros((3, 3, 3), complex))
    with pytest.raises(DataError, match="at least 2 voxels"):
        diaphane.Volume(np.zeros((1, 3, 3), np.uint8))
    with pytest.raises(DataError, match="spacing"):
        diaphane.Volume(np.zeros((3, 3, 3), np.uint8), spacing=(1, 0, 1))
    with pytest.raises(DataError, match="origin"):
        diaphane.Volume(np.zeros((3, 3, 3), np.uint8), origin=(0, float("nan"), 0))


def test_value_range_ignores_nan_and_inf():
    a = smooth_field((8, 7, 6)) * 10 - 3
    a[0, 0, 0] = np.nan
    a[1, 1, 1] = np.inf
    vol = diaphane.Volume(a)
    finite = a[np.isfinite(a)]
    assert vol.value_range == pytest.approx((finite.min(), finite.max()))
    assert vol.nan_count == 1


# -- defaults ---------------------------------------------------------------------

def test_default_transfer_function_is_global_and_semi_transparent():
    vol = small_volume()
    img = diaphane.render(vol, width=32, height=24)
    tf = diaphane.render.__globals__["default_transfer_function"](vol)
    assert tf.domain == pytest.approx(vol.value_range)
    assert max(a for _, a in tf.opacities) <= DEFAULT_MAX_OPACITY
    # the default camera sees the whole volume: the border of the image is empty
    alpha = img.rgba[..., 3]
    assert alpha.max() > 0
    assert alpha[0].max() == 0 and alpha[-1].max() == 0 and alpha[:, 0].max() == 0 and alpha[:, -1].max() == 0


def test_camera_fit_orbit_zoom_pan():
    vol = small_volume()
    cam = diaphane.Camera.fit(vol, azimuth=0, elevation=0)
    assert np.allclose(cam.focal_point, vol.center)
    assert cam.direction == pytest.approx((0, 1, 0))
    side = cam.orbit(90, 0)
    assert side.direction == pytest.approx((-1, 0, 0), abs=1e-12)
    assert side.distance == pytest.approx(cam.distance)
    up = cam.orbit(0, 30)
    assert up.position[2] > cam.position[2]
    assert cam.zoom(2).distance == pytest.approx(cam.distance / 2)
    moved = cam.pan(0.5, 0)
    assert np.allclose(np.subtract(moved.focal_point, cam.focal_point),
                       np.subtract(moved.position, cam.position))
    ortho = diaphane.Camera.fit(vol, projection="orthographic")
    assert ortho.orthographic and ortho.view_height > 0
    assert ortho.zoom(2).view_height == pytest.approx(ortho.view_height / 2)


@pytest.mark.parametrize("kwargs, message", [
    (dict(position=(0, 0, 0), focal_point=(0, 0, 0)), "coincide"),
    (dict(position=(0, -5, 0), view_up=(0, 1, 0)), "parallel"),
    (dict(position=(0, -5, 0), fov=0), "fov"),
    (dict(position=(0, -5, 0), fov=180), "fov"),
    (dict(position=(0, -5, 0), projection="fisheye"), "projection"),
    (dict(position=(0, -5, 0), projection="orthographic"), "view_height"),
    (dict(position=(0, -5, 0), projection="orthographic", view_height=-1), "view_height"),
    (dict(position=(0, float("inf"), 0)), "finite"),
])
def test_bad_cameras_are_named(kwargs, message):
    with pytest.raises(SceneError, match=message):
        diaphane.Camera(**kwargs)


def test_presets_and_bad_transfer_functions():
    names = diaphane.TransferFunction.colormaps()
    assert len(names) >= 6
    for want in ("grayscale", "viridis", "magma", "inferno", "cool-warm", "bone"):
        assert want in names
        tf = diaphane.TransferFunction.preset(want, (10, 20))
        assert tf.domain == (10.0, 20.0)
    with pytest.raises(SceneError, match="colormap"):
        diaphane.TransferFunction.preset("rainbow-unicorn", (0, 1))
    with pytest.raises(SceneError, match=r"\[0, 1\]"):
        diaphane.TransferFunction(colors=[(0, 2, 0, 0)], opacities=[(0, 0), (1, 1)])
    with pytest.raises(SceneError, match="vmin < vmax"):
        diaphane.TransferFunction(colors=[(1, 0, 0, 0)], opacities=[(1, 0.5)])
    with pytest.raises(SceneError, match="4 numbers|expected 4"):
        diaphane.TransferFunction(colors=[(0, 1)], opacities=[(0, 0), (1, 1)])


def test_bad_render_arguments_are_named():
    vol = small_volume()
    with pytest.raises(SceneError, match="method"):
        diaphane.render(vol, method="xray-vision", width=8, height=8)
    with pytest.raises(SceneError, match="step"):
        diaphane.render(vol, step=0, width=8, height=8)
    with pytest.raises(SceneError, match="early_termination"):
        diaphane.render(vol, early_termination=1.5, width=8, height=8)
    with pytest.raises(SceneError, match="image size"):
        diaphane.render(vol, width=0, height=8)
    with pytest.raises(SceneError, match="rectangle"):
        diaphane.render(vol, width=8, height=8, rect=(0, 0, 9, 8))
    with pytest.raises(SceneError, match="crop"):
        diaphane.render(vol, width=8, height=8, crop=((0, 0, 0), (-1, 1, 1)))


# -- renderer invariants ------------------------------------------------------------

def scene(vol):
    lo, hi = vol.value_range
    tf = diaphane.TransferFunction(colors=[(lo, 0, 0.3, 1), (hi, 1, 0.6, 0)],
                                   opacities=[(lo, 0), (lo + 0.55 * (hi - lo), 0), (lo + 0.6 * (hi - lo), 0.6),
                                              (lo + 0.65 * (hi - lo), 0), (hi, 0)])
    return diaphane.Camera.fit(vol, 25, 15), tf


@pytest.mark.parametrize("method", ["composite", "mip", "minip", "average"])
def test_empty_space_skipping_changes_no_bit(method):
    vol = diaphane.Volume(smooth_field((40, 36, 30), seed=2), spacing=(1, 1, 1.5))
    cam, tf = scene(vol)
    for shading in (False, True):
        a = diaphane.render(vol, cam, tf, 64, 48, method=method, shading=shading, early_termination=None)
        b = diaphane.render(vol, cam, tf, 64, 48, method=method, shading=shading, early_termination=None,
                            skipping=False)
        assert np.array_equal(a.rgba, b.rgba)
        if method == "composite":
            assert a.stats["samples"] < b.stats["samples"], "skipping must skip something here"


def test_threads_and_task_shapes_change_no_bit():
    vol = diaphane.Volume(smooth_field((30, 26, 22), seed=4, dtype=np.uint16))
    cam, tf = scene(vol)
    ref = diaphane.render(vol, cam, tf, 50, 40, shading=True, threads=1)
    for threads, tile in [(2, (16, 16)), (3, (8, 4)), (2, (50, 1)), (1, (1, 1))]:
        img = diaphane.render(vol, cam, tf, 50, 40, shading=True, threads=threads, tile=tile)
        assert np.array_equal(img.rgba, ref.rgba)
    # the default shape follows the view: with the volume's x axis up the
    # screen, tall tiles walked column by column
    for up, tiles in [((0, 0, 1), 40 // 2), ((1, 0, 0), 50 // 2)]:  # 50x2 rows, 2x40 columns
        turned = diaphane.Camera(cam.position, cam.focal_point, up, fov=cam.fov)
        auto = diaphane.render(vol, turned, tf, 50, 40, threads=2)
        assert np.array_equal(auto.rgba, diaphane.render(vol, turned, tf, 50, 40, tile=(16, 16)).rgba)
        assert auto.stats["tiles"] == tiles


def test_portable_and_simd_paths_give_the_same_bits(tmp_path):
    """The tile loops compiled for AVX-512 and AVX2 (float32 bricks sampled
    eight lanes at a time) and the baseline one are bit-identical: every method, shading, early
    termination on and off, skipping off, pre-integrated segments unshaded and
    shaded, NaN voxels, a transposed array (strided x axis, gathered corners)
    and uint16 voxels (eight lanes from the bricked copy only)."""
    code = (
        "import numpy as np, diaphane, sys, warnings\n"
        "sys.path.insert(0, %r)\n"
        "from conftest import smooth_field\n"
        "warnings.simplefilter('ignore')\n"
        "a = smooth_field((30, 26, 22), seed=4).astype(np.float32)\n"
        "holes = a.copy(); holes[5:9, 4:12, 6:10] = np.nan\n"
        "out = {}\n"
        "u16 = np.round((a - a.min()) / (a.max() - a.min()) * 4000).astype(np.uint16)\n"
        "for name, arr in [('plain', a), ('nan', holes), ('strided', np.ascontiguousarray(a.transpose(2, 1, 0)).transpose(2, 1, 0)), ('u16', u16)]:\n"
        "    vol = diaphane.Volume(arr)\n"
        "    tf = diaphane.TransferFunction.preset('viridis', (float(np.nanmin(arr)), float(np.nanmax(arr))), 'bands', 0.6)\n"
        "    cam = diaphane.Camera.fit(vol, azimuth=30, elevation=20)\n"
        "    for method in ['composite', 'mip', 'minip', 'average']:\n"
        "        pre = [{'preintegrated': True}, {'preintegrated': True, 'shading': True}] if method == 'composite' else []\n"
        "        for kw in [{}, {'early_termination': None}, {'skipping': False}, {'shading': True}] + pre:\n"
        "            img = diaphane.render(vol, cam, tf, 40, 30, method=method, **kw)\n"
        "            out[f'{name}-{method}-{sorted(kw)}'] = img.rgba\n"
        "np.savez(sys.argv[1], **out)\n"
        "print(diaphane._native.isa())\n" % os.path.dirname(__file__))
    outs = {}
    # "own": the eight-lane paths reading the volume's own voxels, no bricked copy
    for label, isa, budget in (("auto", "auto", None), ("avx2", "avx2", None), ("baseline", "baseline", None), ("own", "auto", "0")):
        env = dict(os.environ, DIAPHANE_ISA=isa)
        env.pop("DIAPHANE_BRICK_BUDGET", None)
        if budget is not None:
            env["DIAPHANE_BRICK_BUDGET"] = budget
        path = tmp_path / f"{label}.npz"
        r = subprocess.run([sys.executable, "-c", code, str(path)], env=env, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        outs[label] = (r.stdout.strip(), dict(np.load(path)))
    assert outs["baseline"][0] == "baseline"
    base = outs["baseline"][1]
    assert len(base) == 72
    for isa in ("auto", "avx2", "own"):
        name, imgs = outs[isa]
        assert imgs.keys() == base.keys()
        for key in imgs:
            assert np.array_equal(imgs[key], base[key], equal_nan=True), f"{key}: {name} and baseline differ"
    assert np.isfinite(base["nan-composite-[]"]).all() and base["nan-composite-[]"][..., 3].max() > 0.1


def test_early_termination_is_close_and_cheaper():
    vol = diaphane.Volume(smooth_field((40, 36, 30), seed=2))
    cam = diaphane.Camera.fit(vol)
    tf = diaphane.TransferFunction.preset("grayscale", vol.value_range, "flat", 0.3)
    exact = diaphane.render(vol, cam, tf, 48, 48, early_termination=None)
    fast = diaphane.render(vol, cam, tf, 48, 48, early_termination=0.99)
    assert fast.stats["samples"] < 0.8 * exact.stats["samples"]
    # remaining transparency below 1 - 0.99 bounds the difference
    assert np.abs(fast.rgba - exact.rgba).max() <= 0.0101


def test_macrocells_are_reclassified_only_when_the_transfer_function_changes():
    vol = small_volume()
    cam, tf = scene(vol)
    first = diaphane.render(vol, cam, tf, 16, 16)
    assert first.stats["built_macrocells"] and first.stats["classified"]
    moved = diaphane.render(vol, cam.orbit(40, 10), tf, 16, 16)
    assert not moved.stats["built_macrocells"] and not moved.stats["classified"]
    other = diaphane.TransferFunction.preset("magma", vol.value_range)
    changed = diaphane.render(vol, cam, other, 16, 16)
    assert not changed.stats["built_macrocells"] and changed.stats["classified"]


@pytest.mark.parametrize("space", ["world", "voxel"])
def test_crop_equals_rendering_the_sub_volume(space):
    vol = small_volume()
    cam, tf = scene(vol)
    (x0, x1), (y0, y1), (z0, z1) = (2, 10), (1, 8), (0, 6)
    if space == "voxel":
        crop = ((x0, y0, z0), (x1, y1, z1))
    else:
        crop = (tuple(o + i * s for o, i, s in zip(vol.origin, (x0, y0, z0), vol.spacing)),
                tuple(o + i * s for o, i, s in zip(vol.origin, (x1, y1, z1), vol.spacing)))
    sub = diaphane.Volume(vol.array[z0:z1 + 1, y0:y1 + 1, x0:x1 + 1], spacing=vol.spacing,
                          origin=tuple(o + i * s for o, i, s in zip(vol.origin, (x0, y0, z0), vol.spacing)))
    a = diaphane.render(vol, cam, tf, 40, 30, crop=crop, crop_space=space, early_termination=None)
    b = diaphane.render(sub, cam, tf, 40, 30, early_termination=None)
    assert np.abs(a.rgba - b.rgba).max() < 1e-6
    assert a.rgba[..., 3].max() > 0


def test_cancel_through_progress_callback():
    vol = diaphane.Volume(smooth_field((60, 60, 60), seed=1))

    class Stop(Exception):
        pass

    def progress(done, total):
        raise Stop

    with pytest.raises(Stop):
        diaphane.render(vol, width=2048, height=2048, early_termination=None, progress=progress, threads=1)


def test_ctrl_c_stops_a_long_render(tmp_path):
    code = ("import diaphane, time, sys\n"
            "vol = diaphane.datasets.marschner_lobb(96)\n"
            "print('ready', flush=True)\n"
            "t = time.time()\n"
            "try:\n"
            "    diaphane.render(vol, width=4096, height=4096, step=0.05, early_termination=None, threads=1)\n"
            "    print('finished', time.time() - t)\n"
            "except KeyboardInterrupt:\n"
            "    print('interrupted', time.time() - t)\n")
    out = interrupted_run(code, 1.0, timeout=30)
    assert out.startswith("interrupted"), out
    assert float(out.split()[1]) < 10


# -- images and scenes --------------------------------------------------------------

def test_image_outputs(tmp_path):
    vol = small_volume()
    cam, tf = scene(vol)
    img = diaphane.render(vol, cam, tf, 31, 23)
    assert img.rgba.dtype == np.float32 and img.rgba.shape == (23, 31, 4)
    assert img.scalar is None
    rgb = img.to_uint8()
    assert rgb.shape == (23, 31, 3) and rgb.dtype == np.uint8
    white = img.to_uint8("white")
    empty = img.rgba[..., 3] == 0
    assert (white[empty] == 255).all() and (rgb[empty] == 0).all()
    rgba8 = img.to_uint8(None)
    assert rgba8.shape == (23, 31, 4)
    path = img.save(tmp_path / "x.png")
    with open(path, "rb") as fh:
        data = fh.read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[16:24] == (31).to_bytes(4, "big") + (23).to_bytes(4, "big")
    assert img._repr_png_()[:4] == b"\x89PNG"
    with pytest.raises(SceneError, match=".png"):
        img.save(tmp_path / "x.jpg")
    x0, y0, x1, y1 = img.bbox
    alpha = img.rgba[..., 3]
    ys, xs = np.nonzero(alpha)
    assert (x0, y0, x1, y1) == (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)


def test_scene_json_round_trip_and_errors(tmp_path):
    vol = small_volume()
    cam, tf = scene(vol)
    s = diaphane.Scene(cam, tf, width=40, height=30, method="mip", shading=True, early_termination=None,
                       crop=((1, 2, 3), (5, 6, 7)), background=[1, 1, 1])
    p = s.save(tmp_path / "scene.json")
    back = diaphane.Scene.load(p)
    assert back.camera == cam and back.transfer_function == tf
    assert back.method == "mip" and back.early_termination is None and back.width == 40
    assert np.array_equal(back.render(vol).rgba, s.render(vol).rgba)
    d = json.loads(open(p).read())
    for mutate, message in [
        (lambda d: d["camera"].pop("position"), "position"),
        (lambda d: d["settings"].update(method="nope"), "method"),
        (lambda d: d["settings"].update(width=-3), "width"),
        (lambda d: d["settings"].update(colour="red"), "colour"),
        (lambda d: d.update(diaphane_scene=99), "diaphane_scene"),
        (lambda d: d["transfer_function"]["opacities"].append([0.5, 7]), r"\[0, 1\]"),
    ]:
        bad = json.loads(json.dumps(d))
        mutate(bad)
        f = tmp_path / "bad.json"
        f.write_text(json.dumps(bad))
        with pytest.raises(SceneError, match=message) as info:
            diaphane.Scene.load(f)
        assert str(f) in str(info.value)
    (tmp_path / "broken.json").write_text("{not json")
    with pytest.raises(SceneError, match="not valid JSON"):
        diaphane.Scene.load(tmp_path / "broken.json")


def test_method_registry_is_rendered_in_full():
    names = diaphane.method_names()
    assert names == [m["name"] for m in _native.methods()]
    vol = small_volume()
    for name in names:
        img = diaphane.render(vol, width=12, height=10, method=name)
        assert np.isfinite(img.rgba).all()
        assert (img.scalar is None) == (name == "composite")


def test_nan_voxels_render_transparent_with_a_warning():
    a = smooth_field((12, 10, 8))
    a[2:5, 3:6, 4:8] = np.nan
    vol = diaphane.Volume(a)
    with pytest.warns(UserWarning, match="NaN"):
        img = diaphane.render(vol, width=24, height=20, shading=True)
    assert np.isfinite(img.rgba).all()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        diaphane.render(vol, width=8, height=8)  # warned once per volume


def test_backend_table_matches_the_binding():
    """One table of backends: Python's ray-casting rows are the binding's, in the same order."""
    from diaphane.render.backends import BACKENDS
    assert [b.native for b in BACKENDS.values() if b.native] == _native.backends()
    assert all(b.native in (None, name) for name, b in BACKENDS.items())
    with pytest.raises(SceneError, match="renderer must be one of"):
        _native.render(small_volume().native(), diaphane.Camera((0, -5, 0)).native(), 8, 8,
                       diaphane.TransferFunction.default((0, 1)).native(), renderer="tpu")

"""Multiresolution: the 2x2x2 reductions against closed forms, the OME-Zarr
pyramid's placement (DESIGN §6), a coarse level rendering like the full level
(as opaque: the opacity reference length is level 0's), parallel == serial at
every level, the level option of the commands, and the viewer's coarse level
while moving."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

import diaphane
from diaphane.drivers import SingleDriver, SortLastDriver
from diaphane.errors import DataError, SceneError
from diaphane.io import open_source, open_volume
from diaphane.io.pyramid import level_dims, level_geometry, levels_of, multiscales, reduce2, write_pyramid
from diaphane.model.scene import Scene
from diaphane.transport import SelfComm, run_threads

pytest.importorskip("zarr", reason="pip install zarr for the pyramid tests")


def test_reduce2_mean_max_min_are_the_block_reductions():
    rng = np.random.default_rng(1)
    a = rng.integers(0, 1000, (5, 6, 7)).astype(np.uint16)  # odd sizes: partial blocks at the ends
    for how, fn in (("mean", np.mean), ("max", np.max), ("min", np.min)):
        got = reduce2(a, how)
        assert got.shape == (3, 3, 4) and got.dtype == a.dtype
        for k in range(3):
            for j in range(3):
                for i in range(4):
                    block = a[2 * k:2 * k + 2, 2 * j:2 * j + 2, 2 * i:2 * i + 2]
                    want = np.rint(fn(block.astype(np.float64)))
                    assert got[k, j, i] == want, (how, k, j, i)


def test_reduce2_ignores_nan_and_keeps_float32():
    a = np.arange(8, dtype=np.float32).reshape(2, 2, 2)
    a[0, 0, 0] = np.nan
    assert reduce2(a, "mean")[0, 0, 0] == pytest.approx(np.mean(np.arange(1, 8)))
    assert reduce2(a, "max")[0, 0, 0] == 7 and reduce2(a, "min")[0, 0, 0] == 1
    a[:] = np.nan
    assert np.isnan(reduce2(a, "mean")[0, 0, 0]) and np.isnan(reduce2(a, "max")[0, 0, 0])
    assert reduce2(a, "mean").dtype == np.float32
    with pytest.raises(DataError, match="unknown reduction 'median'"):
        reduce2(a, "median")


def blob(dims):
    """A smooth Gaussian blob (averaging 2x2x2 blocks barely changes it), indexed [z, y, x]."""
    nx, ny, nz = dims
    z, y, x = np.meshgrid(np.linspace(-1, 1, nz), np.linspace(-1, 1, ny), np.linspace(-1, 1, nx), indexing="ij")
    return np.exp(-((x - 0.1) ** 2 + (y + 0.2) ** 2 + z ** 2) / 0.4).astype(np.float32)


@pytest.fixture(scope="module")
def smooth():
    return diaphane.Volume(blob((41, 36, 30)), spacing=(0.5, 0.5, 0.8), origin=(1.0, -2.0, 3.0), name="smooth")


@pytest.fixture(scope="module")
def store(smooth, tmp_path_factory):
    path = str(tmp_path_factory.mktemp("pyr") / "smooth.zarr")
    write_pyramid(smooth, path, levels=3, chunks=16)
    return path


def test_pyramid_levels_follow_the_ngff_placement(store, smooth):
    import zarr
    levels = multiscales(store, zarr.open_group(store, mode="r").attrs)
    assert [lv.path for lv in levels] == ["0", "1", "2"]
    for k in range(3):
        src = open_source(store, level=k)
        assert src.dims == level_dims(smooth.dims, k) == tuple(math.ceil(d / 2 ** k) for d in smooth.dims)
        sp, org = level_geometry(smooth.spacing, smooth.origin, k)
        assert src.spacing == pytest.approx(sp) and src.origin == pytest.approx(org)
        # first voxel centre (2^k - 1)/2 level-0 voxels in; the domains differ by less than one coarse voxel
        assert np.allclose(np.subtract(src.origin, smooth.origin), (2 ** k - 1) / 2 * np.array(smooth.spacing))
        hi = np.add(src.origin, np.multiply(np.subtract(src.dims, 1), src.spacing))
        assert np.all(np.abs(hi - np.array(smooth.bounds[1])) < np.array(src.spacing))
        assert src.opacity_unit == (None if k == 0 else pytest.approx(0.5))
    lv1 = open_volume(store, level=1)
    assert np.array_equal(lv1.array, reduce2(smooth.array, "mean"))
    assert lv1.opacity_unit == pytest.approx(0.5)


def test_bad_levels_are_named(store, tmp_path, smooth):
    with pytest.raises(DataError, match=r"no level 3: the image has levels 0\.\.2"):
        open_source(store, level=3)
    plain = str(tmp_path / "plain.zarr")
    import zarr
    zarr.save_array(plain, smooth.array)
    with pytest.raises(DataError, match="needs an OME-Zarr multiscale image"):
        open_source(plain, level=1)
    assert open_source(plain, level=0).dims == smooth.dims
    with pytest.raises(DataError, match="already exists"):
        write_pyramid(smooth, store)
    with pytest.raises(DataError, match="unknown codec 'lzma'"):
        write_pyramid(smooth, str(tmp_path / "x.zarr"), codec="lzma")
    with pytest.raises(DataError, match="do not fit dims"):
        write_pyramid(smooth, str(tmp_path / "y.zarr"), levels=9)


def _scene(vol, **kw):
    cam = diaphane.Camera.fit(vol, 35, 25)
    tf = diaphane.TransferFunction.preset("viridis", vol.value_range, "ramp", 0.25)
    return Scene(cam, tf, 96, 80, early_termination=None, **kw)


def _u8(img):
    return img.to_uint8().astype(np.int32)


def test_a_coarse_level_renders_like_the_full_level(store, smooth):
    """Level k of a smooth field renders like level 0, the full level it was
    averaged from.  Tolerances in 8 bits, from what the averaging and the coarser
    step change: mean difference at most 0.5/255 (k=1) and 1.5/255 (k=2), 99 % of
    the pixels within 4/255 and 16/255 (the silhouette moves by less than one
    coarse voxel).  And as opaque: the total opacity stays within 2 %, while with
    the coarse level's own min(spacing) as opacity reference it drops by a third."""
    scene = _scene(smooth)
    with SingleDriver(SelfComm(), open_source(store)) as d:
        imgs = [d.frame(scene.replace(level=k)) for k in range(3)]
    ref = _u8(imgs[0])
    alpha0 = imgs[0].rgba[..., 3].mean()
    for k, mean_tol, p99_tol in ((1, 0.5, 4), (2, 1.5, 16)):
        diff = np.abs(_u8(imgs[k]) - ref)
        assert diff.mean() <= mean_tol and np.percentile(diff, 99) <= p99_tol, (k, diff.mean())
        assert imgs[k].rgba[..., 3].mean() == pytest.approx(alpha0, rel=0.02), k
    coarse = open_volume(store, level=2)
    coarse.opacity_unit = None  # opacity per coarse voxel: 4x more transparent per world length
    wrong = diaphane.render(coarse, scene=scene)
    assert wrong.rgba[..., 3].mean() < alpha0 * 0.67
    assert np.abs(_u8(wrong) - ref).mean() > 3 * np.abs(_u8(imgs[2]) - ref).mean()


@pytest.mark.parametrize("n", [2, 3, 5])
def test_parallel_equals_serial_at_every_level(store, n):
    src = open_source(store)
    scene = _scene(src.volume(0))
    with SingleDriver(SelfComm(), src) as d:
        serial = [d.frame(scene.replace(level=k)) for k in range(3)]

    def body(comm):
        with SortLastDriver(comm, open_source(store), strategy="radix-k") as d:
            return [d.frame(scene.replace(level=k)) for k in range(3)]

    par = run_threads(n, body)[0]
    for k in range(3):
        assert np.abs(par[k].rgba - serial[k].rgba).max() <= 1e-5, k


def test_in_memory_levels_are_shared_and_parallel_equals_serial(smooth):
    scene = _scene(smooth, level=1)
    serial = SingleDriver(SelfComm(), smooth).frame(scene)
    par = run_threads(3, lambda c: SortLastDriver(c, smooth).frame(scene))[0]
    assert np.abs(par.rgba - serial.rgba).max() <= 1e-5
    lv = levels_of(smooth)
    assert lv.kind == "memory" and lv.get(1) is lv.get(1)
    assert np.array_equal(lv.get(1).array, reduce2(smooth.array))


def test_scene_level_is_checked_and_saved(tmp_path, store):
    with pytest.raises(SceneError, match="level must be an integer >= 0"):
        Scene(None, None, level=-1)
    cam = diaphane.Camera.fit(open_volume(store))
    tf = diaphane.TransferFunction.default((0, 1))
    s = Scene(cam, tf, level=2)
    p = s.save(tmp_path / "s.json")
    assert Scene.load(p).level == 2
    with SingleDriver(SelfComm(), open_source(store)) as d:
        with pytest.raises(DataError, match=r"level 4 out of range: the data has levels 0\.\.2"):
            d.frame(s.replace(level=4))


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "diaphane", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=300)


def test_pyramid_command_and_level_option(tmp_path):
    out = str(tmp_path / "ml.zarr")
    r = _cli("pyramid", "--demo", "marschner-lobb", "--demo-size", "40", out, "--chunks", "16", "--reduce", "max",
             "--levels", "3")
    assert r.returncode == 0, r.stderr
    assert "level 2: 10x10x10 voxels" in r.stdout
    attrs = json.load(open(os.path.join(out, ".zattrs")))
    assert attrs["multiscales"][0]["type"] == "max" and len(attrs["multiscales"][0]["datasets"]) == 3
    r = _cli("info", out, "--level", "1", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["dims"] == [20, 20, 20]
    png = str(tmp_path / "l1.png")
    r = _cli("render", out, "--level", "1", "--size", "64x64", "-o", png, "-q")
    assert r.returncode == 0 and os.path.getsize(png) > 100, r.stderr
    r = _cli("render", out, "--level", "7", "-o", png)
    assert r.returncode == 2 and "no level 7: the image has levels 0..2" in r.stderr
    r = _cli("pyramid", "--demo", "marschner-lobb", out)
    assert r.returncode == 2 and "already exists" in r.stderr
    r = _cli("pyramid", "--demo", "marschner-lobb", str(tmp_path / "x.png"))
    assert r.returncode == 2 and "ending in .zarr" in r.stderr


def test_viewer_moves_on_a_coarse_level_and_refines_to_the_full_level(smooth):
    """While the camera moves the frames sample a coarser level (the header's data
    level); once the view is still, the refined frame samples level 0 and equals
    a direct render."""
    pytest.importorskip("websockets", reason="pip install websockets for the viewer tests")
    pytest.importorskip("aiohttp", reason="pip install aiohttp to run the server")
    import asyncio
    from diaphane.drivers import open_driver
    from test_server import Running, camera_msg, connect, next_frame, run

    driver = open_driver(SelfComm(), smooth)
    assert driver.level_count >= 3
    r = Running(driver, smooth)
    try:
        async def body():
            ws, _ = await connect(r)
            await ws.send(json.dumps({"type": "settings", "interaction_fps": 240, "codec": "raw", "seq": 1}))
            await next_frame(ws, lambda f: f["seq"] >= 1 and f["level"] == 1)
            cam = r.state.camera
            for i in range(6):
                cam = cam.orbit(4, 0)
                await ws.send(camera_msg(cam, 10 + i, interacting=True))
                await asyncio.sleep(0.02)
            moving = await next_frame(ws, lambda f: f["seq"] >= 10 and f["level"] == 0)
            still = await next_frame(ws, lambda f: f["seq"] >= 15 and f["level"] == 1)
            await ws.close()
            return moving, still

        moving, still = run(body())
    finally:
        r.stop()
    assert moving["data_level"] >= 1 and (moving["full_w"], moving["full_h"]) == (64, 64)
    assert still["data_level"] == 0 and (still["full_w"], still["full_h"]) == (128, 128)
    st = r.server.state
    ref = diaphane.render(smooth, st.camera, st.transfer_function(), 128, 128, step=st.step)
    got = np.frombuffer(still["payload"], np.uint8).reshape(128, 128, 3)
    assert np.array_equal(got, ref.to_uint8(st.background))


def test_render_api_takes_a_level(store, smooth):
    scene = _scene(smooth)
    want = SingleDriver(SelfComm(), open_source(store)).frame(scene.replace(level=1))
    got = diaphane.render(open_volume(store), scene=scene, level=1)
    assert np.abs(got.rgba - want.rgba).max() <= 1e-6
    mem = diaphane.render(smooth, scene=scene, level=1)  # an in-memory volume's own level 1
    assert np.abs(mem.rgba - want.rgba).max() <= 1e-6


def test_an_oriented_volume_keeps_its_direction_in_the_pyramid(smooth, tmp_path):
    """NGFF 0.4 has no rotation: writing an oriented volume warns, keeps the
    direction in the store's own 'diaphane' attributes and reads it back, so
    every level stands where the in-memory levels do (their first voxel moved
    along the turned index axes) and renders the same."""
    from diaphane.errors import DataWarning
    d = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    vol = diaphane.Volume(np.asarray(smooth.array), spacing=smooth.spacing, origin=smooth.origin, direction=d)
    path = str(tmp_path / "turned.zarr")
    with pytest.warns(DataWarning, match="no rotation"):
        write_pyramid(vol, path, levels=3, chunks=16)
    cam = diaphane.Camera.fit(vol, 30, 20)
    for k in range(3):
        written = open_volume(path, level=k)
        mem = levels_of(vol).get(k)
        assert np.allclose(np.asarray(written.direction), d)
        assert np.allclose(written.origin, mem.origin) and np.allclose(written.spacing, mem.spacing)
        a = diaphane.render(mem, cam, width=40, height=32, early_termination=None)
        b = diaphane.render(written, cam, width=40, height=32, early_termination=None)
        assert np.abs(a.rgba - b.rgba).max() <= 1e-5, k


def test_pre_integrated_coarse_levels_in_parallel_equal_serial(store):
    """A coarse level's bricks get the ghost planes pre-integration needs
    (⌈step⌉ + 1), as level 0's do: sort-last at every level equals serial."""
    src = open_source(store)
    scene = _scene(src.volume(0), preintegrated=True)
    with SingleDriver(SelfComm(), src) as d:
        serial = [d.frame(scene.replace(level=k)) for k in range(3)]

    def body(comm):
        with SortLastDriver(comm, open_source(store)) as d:
            return [d.frame(scene.replace(level=k)) for k in range(3)]

    par = run_threads(3, body)[0]
    for k in range(3):
        assert np.abs(par[k].rgba - serial[k].rgba).max() <= 1e-5, k

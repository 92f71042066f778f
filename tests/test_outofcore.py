"""Out-of-core rendering from chunked, compressed storage: the image equals the
in-core image (early termination off; float32 rounding of the extra "over"
steps between bricks, well inside the 1/255 parity tolerance), the cache never
holds more than the budget, a brick is read at most once per frame and not
again while cached, sort-last ranks render their bricks out of core too, and a
volume four times the budget renders within budget + 25 % of resident memory
(a subprocess, `slow`)."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

import diaphane
from diaphane.drivers import SingleDriver, SortLastDriver
from diaphane.errors import SceneError
from diaphane.io import open_source
from diaphane.model.scene import Scene
from diaphane.render.bricked import BrickGrid, OutOfCore, brick_cuts
from diaphane.transport import SelfComm, run_threads

from conftest import smooth_field

zarr = pytest.importorskip("zarr", reason="pip install zarr for the out-of-core tests")

DIMS = (70, 64, 52)


def write_zarr(path, arr, chunks=(16, 16, 16), codec="zstd"):
    import numcodecs
    comp = {"zstd": numcodecs.Zstd(level=1), "blosc": numcodecs.Blosc(cname="lz4"), "gzip": numcodecs.GZip(1)}[codec]
    a = zarr.open_array(path, mode="w", shape=arr.shape, chunks=chunks, dtype=arr.dtype, compressor=comp,
                        zarr_format=2)
    a[:] = arr
    a.attrs["spacing"] = [0.7, 0.6, 0.9]
    return path


@pytest.fixture(scope="module")
def field():
    return smooth_field(DIMS, seed=5, dtype=np.uint16)


@pytest.fixture(scope="module")
def zstore(field, tmp_path_factory):
    return write_zarr(str(tmp_path_factory.mktemp("ooc") / "f.zarr"), field)


def scene_for(vol, **kw):
    cam = diaphane.Camera.fit(vol, 40, 25)
    tf = diaphane.TransferFunction.preset("viridis", vol.value_range, "ramp", 0.2)
    return Scene(cam, tf, 112, 96, early_termination=None, **kw)


def in_core(path, scene):
    vol = open_source(path).volume(0)
    return SingleDriver(SelfComm(), vol).frame(scene)


def test_out_of_core_equals_in_core_and_reads_each_brick_at_most_once(zstore):
    vol = open_source(zstore).volume(0)
    scene = scene_for(vol, shading=True)
    ref = in_core(zstore, scene)
    budget = 400_000  # bytes: a few bricks of 16^3 chunks with their ghost layers, of 1.7 MB of voxels
    src = open_source(zstore)
    asked = []
    read = src.read_brick
    src.read_brick = lambda box, t=0: asked.append(box) or read(box, t)
    with SingleDriver(SelfComm(), src, memory_budget=budget) as d:
        cache = d.pyramid.ooc.cache
        grid = d.pyramid.ooc.grids[0]
        frames = []
        for _ in range(3):
            asked.clear()
            img = d.frame(scene)
            frames.append(list(cache.frame_reads))
            # most ghost layers come from the neighbours in the cache, not from the chunks again
            owned = sum(np.prod([b - a for a, b in grid.owned[k[2]]]) for k in cache.frame_reads)
            stored = sum(np.prod([b - a for a, b in grid.stored[k[2]]]) for k in cache.frame_reads)
            got = sum(np.prod([b - a for a, b in box]) for box in asked)
            assert owned <= got <= owned + 0.6 * (stored - owned)
            assert np.abs(img.rgba - ref.rgba).max() <= 2e-5
            assert np.abs(img.to_uint8().astype(int) - ref.to_uint8().astype(int)).max() <= 1
            assert cache.peak <= budget
        bricks = img.stats["bricks"]
        assert bricks > 8
    for reads in frames:
        assert len(reads) == len(set(reads)) <= bricks  # at most once per frame
    # alternating traversal: the bricks the last frame touched last are still cached
    assert len(frames[1]) < bricks and len(frames[2]) < bricks
    assert d.domain.value_range == vol.value_range


def test_a_budget_that_holds_everything_reads_once(zstore):
    scene = scene_for(open_source(zstore).volume(0))
    with SingleDriver(SelfComm(), open_source(zstore), memory_budget=64 << 20) as d:
        d.frame(scene)
        d.frame(scene)
        assert d.pyramid.ooc.cache.frame_reads == []


@pytest.mark.parametrize("method", ["mip", "average"])
def test_projections_out_of_core(zstore, method):
    scene = scene_for(open_source(zstore).volume(0), method=method)
    ref = in_core(zstore, scene)
    with SingleDriver(SelfComm(), open_source(zstore), memory_budget=300_000) as d:
        img = d.frame(scene)
    assert np.allclose(img.scalar, ref.scalar, rtol=1e-5, equal_nan=True)


@pytest.mark.parametrize("codec", ["blosc", "gzip"])
def test_other_codecs(field, tmp_path, codec):
    path = write_zarr(str(tmp_path / f"{codec}.zarr"), field, chunks=(20, 24, 28), codec=codec)
    scene = scene_for(open_source(path).volume(0))
    ref = in_core(path, scene)
    with SingleDriver(SelfComm(), open_source(path), memory_budget=500_000) as d:
        assert np.abs(d.frame(scene).rgba - ref.rgba).max() <= 2e-5


@pytest.mark.parametrize("compression", ["gzip", "zstd"])
def test_hdf5_chunks(field, tmp_path, compression):
    h5py = pytest.importorskip("h5py", reason="pip install h5py for HDF5")
    kw = {"compression": "gzip", "compression_opts": 1}
    if compression == "zstd":
        hdf5plugin = pytest.importorskip("hdf5plugin", reason="pip install hdf5plugin for zstd in HDF5")
        kw = dict(hdf5plugin.Zstd())
    path = str(tmp_path / "f.h5")
    with h5py.File(path, "w") as f:
        f.create_dataset("data", data=field, chunks=(16, 16, 16), **kw)
    src = open_source(path)
    scene = scene_for(src.volume(0))
    ref = in_core(path, scene)
    with SingleDriver(SelfComm(), open_source(path), memory_budget=400_000) as d:
        assert np.abs(d.frame(scene).rgba - ref.rgba).max() <= 2e-5
        assert d.pyramid.ooc.grids[0].nbytes[0] < 400_000 / 4


@pytest.mark.parametrize("n", [2, 3])
def test_sort_last_ranks_render_their_bricks_out_of_core(zstore, n):
    scene = scene_for(open_source(zstore).volume(0))
    ref = in_core(zstore, scene)

    def body(comm):
        with SortLastDriver(comm, open_source(zstore), memory_budget=250_000) as d:
            img = d.frame(scene)
            return img, d.pyramid.ooc.cache.peak

    out = run_threads(n, body)
    assert np.abs(out[0][0].rgba - ref.rgba).max() <= 2e-5
    assert all(peak <= 250_000 for _, peak in out)


def test_bricks_follow_the_chunks_and_fit_the_budget():
    cuts = brick_cuts(((0, 100), (0, 64), (10, 50)), (100, 64, 50), 2, 8 * 35 ** 3 * 2, chunks=(16, 16, 16))
    assert cuts[0] == [0, 32, 64, 96, 100] and cuts[1] == [0, 32, 64] and cuts[2] == [10, 32, 50]
    src = diaphane.Volume(np.zeros((50, 64, 100), np.uint8))
    grid = BrickGrid(src, None, 1 << 16, brick=20)
    owned = np.zeros((50, 64, 100), np.int32)
    for (x0, x1), (y0, y1), (z0, z1) in grid.owned:
        owned[z0:z1, y0:y1, x0:x1] += 1
    assert (owned == 1).all()  # the bricks tile the box


def test_a_brick_larger_than_the_budget_is_refused(zstore):
    scene = scene_for(open_source(zstore).volume(0))
    with pytest.raises(SceneError, match="exceeds the memory budget of 1000 bytes"):
        with SingleDriver(SelfComm(), open_source(zstore), memory_budget=1000, brick=16) as d:
            d.frame(scene)
    with pytest.raises(SceneError, match="memory budget must be positive"):
        OutOfCore(0)


def test_render_command_takes_a_memory_budget(zstore, tmp_path):
    out = str(tmp_path / "o.png")
    r = subprocess.run([sys.executable, "-m", "diaphane", "render", zstore, "--memory-budget", "0.5", "--size",
                        "64x64", "--early-termination", "off", "-o", out, "-q"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0 and os.path.getsize(out) > 100, r.stderr
    r = subprocess.run([sys.executable, "-m", "diaphane", "render", zstore, "--memory-budget", "1",
                        "--parallel", "sort-first", "--ranks", "2", "-o", out], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 2 and "--memory-budget renders single-process or sort-last" in r.stderr


RSS_SCRIPT = r"""
import sys, numpy as np, diaphane
from diaphane.drivers import SingleDriver
from diaphane.io import open_source
from diaphane.model.scene import Scene
from diaphane.transport import SelfComm
path, budget, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
src = open_source(path)
with SingleDriver(SelfComm(), src, memory_budget=budget) as d:
    cam = diaphane.Camera.fit(d.domain, 40, 25)
    tf = diaphane.TransferFunction.preset("viridis", d.domain.value_range, "ramp", 0.05)
    img = d.frame(Scene(cam, tf, 256, 256, early_termination=None))
    np.save(out, img.rgba)
    # VmHWM: this process's own peak (ru_maxrss would include the parent's pages at the fork)
    hwm = int(open("/proc/self/status").read().split("VmHWM:")[1].split()[0]) * 1024
    print(hwm, d.pyramid.ooc.cache.peak)
"""


@pytest.mark.slow
def test_a_volume_four_times_the_budget_renders_within_it(tmp_path):
    """2 GiB of uint16 (1024^3) in zstd chunks of 64^3, a 512 MiB budget: the
    subprocess's peak resident memory stays under budget + 25 %, and the image
    equals the in-core render of the same data."""
    from diaphane.datasets import write_chunked_field
    path = write_chunked_field(str(tmp_path / "big.zarr"), 1024, 64)
    budget = 512 << 20
    out = str(tmp_path / "ooc.npy")
    r = subprocess.run([sys.executable, "-c", RSS_SCRIPT, path, str(budget), out], capture_output=True, text=True,
                       timeout=3000)
    assert r.returncode == 0, r.stderr
    rss, peak = (int(v) for v in r.stdout.split()[-2:])
    assert peak <= budget
    assert rss <= budget * 1.25, f"peak RSS {rss / 2**20:.0f} MiB for a {budget >> 20} MiB budget"
    vol = open_source(path).volume(0)
    cam = diaphane.Camera.fit(vol, 40, 25)
    tf = diaphane.TransferFunction.preset("viridis", vol.value_range, "ramp", 0.05)
    ref = diaphane.render(vol, cam, tf, 256, 256, early_termination=None)
    got = np.load(out)
    assert np.abs(got - ref.rgba).max() <= 1 / 255


def test_render_api_takes_a_memory_budget(zstore):
    vol = open_source(zstore).volume(0)
    scene = scene_for(vol)
    ref = diaphane.render(vol, scene=scene)
    for data in (open_source(zstore), vol):  # a source, or a volume read from one: its source is used
        img = diaphane.render(data, scene=scene, memory_budget=300_000)
        assert np.abs(img.rgba - ref.rgba).max() <= 2e-5
        assert img.stats["brick_reads"] > 0 and img.stats["memory_budget"] == 300_000
    with pytest.raises(SceneError, match="volume must be a diaphane.Volume"):
        diaphane.render(open_source(zstore), scene=scene)


@pytest.mark.parametrize("direction", [[[0, -1, 0], [1, 0, 0], [0, 0, 1]], [[1, 0, 0], [0, -1, 0], [0, 0, 1]],
                                       [[0.36, 0.48, -0.8], [-0.8, 0.6, 0], [0.48, 0.64, 0.6]]],
                         ids=["rotation", "reflection", "oblique"])
def test_an_oriented_volume_out_of_core_equals_in_core(direction):
    """The bricks of an oriented volume (DESIGN §6) are boxes of its index frame:
    they are ordered, culled and clipped there (the camera moved into it), so a
    budget changes no pixel, alone and in a sort-last run."""
    vol = diaphane.Volume(smooth_field((40, 36, 30), seed=2), spacing=(1.0, 1.2, 0.9), origin=(-3, 1, 2),
                          direction=np.array(direction, float))
    for cam in (diaphane.Camera.fit(vol, 40, 25), diaphane.Camera.fit(vol, 200, -30, projection="orthographic")):
        for method in ("composite", "mip"):
            ref = diaphane.render(vol, cam, width=48, height=40, method=method, early_termination=None)
            ooc = diaphane.render(vol, cam, width=48, height=40, method=method, early_termination=None,
                                  memory_budget=60_000)
            assert ooc.stats["bricks"] > 8
            assert np.abs(ooc.rgba - ref.rgba).max() <= 2e-5, (method, np.abs(ooc.rgba - ref.rgba).max())
    scene = Scene(cam, diaphane.TransferFunction.default(vol.value_range), 48, 40, early_termination=None)
    ref = diaphane.render(vol, scene=scene)

    def body(comm):
        with SortLastDriver(comm, vol, memory_budget=60_000) as d:
            return d.frame(scene)

    assert np.abs(run_threads(2, body)[0].rgba - ref.rgba).max() <= 2e-5


def test_budgets_of_two_or_three_bricks_never_hang(tmp_path):
    """With room for only two or three bricks the read-ahead could hold the room
    the frame's own brick waited for, and both waited for ever (an audit found
    it at 60 kB).  The frame's brick now comes first (a brick read ahead and not
    yet taken is dropped), and a budget that cannot make progress is an error,
    never a wait without end."""
    import threading
    a = (np.random.default_rng(0).random((36, 44, 52)) * 1000).astype(np.float32)
    path = str(tmp_path / "small.zarr")
    z = zarr.open_array(path, mode="w", shape=a.shape, chunks=(12, 16, 16), dtype=a.dtype, zarr_format=2)
    z[:] = a
    vol = diaphane.Volume(a)
    tf = diaphane.TransferFunction.preset("viridis", (0, 1000), "ramp", 0.2)
    cam = diaphane.Camera.fit(vol, 40, 25)
    ref = diaphane.render(vol, cam, tf, 48, 40, early_termination=None)
    for budget in (40_000, 45_000, 60_000, 100_000):
        out = {}

        def run():
            try:
                out["img"] = diaphane.render(open_source(path), cam, tf, 48, 40, early_termination=None,
                                             memory_budget=budget)
            except Exception as exc:  # noqa: BLE001 - reported below
                out["err"] = exc

        th = threading.Thread(target=run, daemon=True)
        th.start()
        th.join(120)
        assert not th.is_alive(), f"memory_budget={budget}: the render hangs"
        assert "err" not in out, out.get("err")
        assert np.abs(out["img"].rgba - ref.rgba).max() <= 2e-5, budget


def test_pre_integrated_frames_out_of_core_store_the_ghosts_they_need(zstore):
    """Pre-integration reads each segment's back sample up to a step beyond the
    owned box (DESIGN §6: ⌈step⌉ + 1 ghost planes): the bricks are made again
    with them instead of refusing the frame, and the image is the in-core one,
    alone, in a sort-last run and at a step that needs three planes."""
    vol = open_source(zstore).volume(0)
    for step in (0.5, 1.5):
        scene = scene_for(vol, preintegrated=True, step=step)
        ref = in_core(zstore, scene)
        img = diaphane.render(open_source(zstore), scene=scene, memory_budget=250_000)
        assert img.stats["bricks"] > 4
        assert np.abs(img.rgba - ref.rgba).max() <= 2e-5, step

        def body(comm):
            with SortLastDriver(comm, open_source(zstore), memory_budget=250_000) as d:
                return d.frame(scene)

        assert np.abs(run_threads(2, body)[0].rgba - ref.rgba).max() <= 2e-5, step

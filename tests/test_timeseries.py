"""Time-varying volumes: processor groups, prefetching within a memory budget,
frames in order, and the animate command."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import diaphane
from diaphane import _native
from diaphane.io.series import ArraySeries, open_series
from diaphane.drivers import series as ts
from diaphane.parallel.comm import run_threads

STEPS = 6


@pytest.fixture(scope="module")
def series_setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("series")
    arr = diaphane.datasets.time_varying_array(28, STEPS)
    for t in range(STEPS):  # one file per step
        np.save(d / f"step_{t:02d}.npy", arr[t])
    ser = open_series(str(d / "step_*.npy"))
    tf = diaphane.TransferFunction.preset("inferno", ser.value_range(), "ramp", 0.3)
    cam = diaphane.Camera.fit(diaphane.Volume(arr[0]), 30, 20)
    refs = [diaphane.render(diaphane.Volume(arr[t]), cam, tf, 40, 32, early_termination=None).to_uint8()
            for t in range(STEPS)]
    return ser, tf, cam, refs


def collect(n, ser, cam, tf, **kw):
    frames = {}

    def write(t, data):
        assert t not in frames and t == len(frames), f"frame {t} out of order (have {sorted(frames)})"
        frames[t] = np.frombuffer(data, np.uint8).reshape(32, 40, 3)

    res = run_threads(n, ts.render_series, ser, cam, tf, 40, 32, frame_format="rgb", write=write,
                      early_termination=None, **kw)[0]
    return frames, res


@pytest.mark.parametrize("parallel", ["sort-last", "sort-first"])
@pytest.mark.parametrize("n", [2, 4])
def test_every_group_count_gives_the_single_step_frames(series_setup, n, parallel):
    ser, tf, cam, refs = series_setup
    for groups in sorted({1, 2, n}):
        frames, res = collect(n, ser, cam, tf, groups=groups, parallel=parallel)
        assert sorted(frames) == list(range(STEPS))
        for t in range(STEPS):
            assert np.array_equal(frames[t], refs[t]), (parallel, n, groups, t)
        assert res.summary()["frames"] == STEPS and res.groups == groups


def test_order_and_budget_under_random_delays(series_setup):
    ser, tf, cam, refs = series_setup
    rng = np.random.default_rng(3)
    delays = {t: float(rng.uniform(0, 0.04)) for t in range(STEPS)}
    step_bytes = int(np.prod(ser.dims)) * 4
    budget = int(1.5 * step_bytes)  # room for one step beyond the one being rendered, no more
    for groups in (1, 2, 4):
        frames, res = collect(4, ser, cam, tf, groups=groups, parallel="sort-first", budget=budget,
                              read_delay=lambda t: delays[t])
        assert sorted(frames) == list(range(STEPS))
        assert all(np.array_equal(frames[t], refs[t]) for t in range(STEPS))
        assert max(res.budget_peak.values()) <= budget, res.budget_peak
    with pytest.raises(diaphane.DiaphaneError, match="exceeds the memory budget"):
        collect(2, ser, cam, tf, groups=1, parallel="sort-first", budget=step_bytes // 2)


def test_prefetch_hides_the_read_time(tmp_path):
    """64 steps stored as files, 6 ms of latency on every read (less where a
    step renders in under 15 ms): with the reads
    overlapped the run is faster by most of the total read time (shown per
    stage: the render loop no longer waits for data).  The renders use one
    thread so that the reader has a core of its own, and each setting runs
    three times, interleaved, its best run counting: a loaded machine slows
    single runs, not the best of three."""
    arr = diaphane.datasets.time_varying_array(40, 64)
    for t in range(64):
        np.save(tmp_path / f"s{t:03d}.npy", arr[t])
    ser = open_series(str(tmp_path / "s*.npy"))
    tf = diaphane.TransferFunction.preset("viridis", ser.value_range(), "flat", 0.05)
    cam = diaphane.Camera.fit(diaphane.Volume(arr[0]))
    # the latency stays below the render time of a step (6 ms where a render
    # takes 15 ms or more), so the scene is render-bound on a fast machine too
    vol0 = diaphane.Volume(arr[0])
    t_render = min(diaphane.render(vol0, cam, tf, 112, 112, early_termination=None, step=0.25,
                                   threads=1).stats["seconds"] for _ in range(5))
    read_latency = min(0.006, 0.4 * t_render)
    runs: dict[bool, list] = {True: [], False: []}
    for _ in range(3):
        for prefetch in (True, False):
            res = run_threads(1, ts.render_series, ser, cam, tf, 112, 112, write=None, prefetch=prefetch,
                              read_delay=lambda t: read_latency, early_termination=None, step=0.25,
                              threads=1)[0]
            runs[prefetch].append(res)
    best = {p: min(rs, key=lambda r: r.overall) for p, rs in runs.items()}
    saved = best[False].overall - best[True].overall
    total_read = sum(r["read"] for r in best[True].records)
    render = sum(r["render"] for r in best[True].records)
    assert render > total_read, "the scene must be render-bound for reads to hide completely"
    assert saved > 0.5 * total_read, (saved, total_read)
    waited_with = sum(r["read_wait"] for r in best[True].records)
    waited_without = sum(r["read_wait"] for r in best[False].records)
    assert waited_with < 0.3 * waited_without, (waited_with, waited_without)


def test_real_4d_nifti():
    import importlib.util
    spec = importlib.util.find_spec("nibabel")
    if spec is None:
        pytest.skip("nibabel is not installed")
    path = os.path.join(spec.submodule_search_locations[0], "tests", "data", "example4d.nii.gz")
    if not os.path.exists(path):
        pytest.skip(f"{path} is not there")
    ser = open_series(path)          # its oblique affine is the series' orientation
    assert ser.direction != ((1, 0, 0), (0, 1, 0), (0, 0, 1))
    assert ser.n_steps == 2 and ser.dims == (128, 96, 24)
    lo, hi = ser.value_range()
    tf = diaphane.TransferFunction.preset("grayscale", (lo, hi), "ramp", 0.2)
    cam = diaphane.Camera.fit(type("D", (), {"bounds": ((0, 0, 0), tuple((n - 1) * s for n, s in zip(
        ser.dims, ser.spacing)))})(), 20, 30)
    frames = {}
    run_threads(2, ts.render_series, ser, cam, tf, 48, 40, groups=2, frame_format="rgb",
                write=lambda t, d: frames.__setitem__(t, np.frombuffer(d, np.uint8)))
    for t in range(2):
        vol = diaphane.Volume(ser.read(None, t), ser.spacing, ser.origin, ser.direction)
        assert np.array_equal(frames[t], diaphane.render(vol, cam, tf, 48, 40).to_uint8().reshape(-1))


def test_sampled_value_range_and_series_errors(tmp_path):
    arr = diaphane.datasets.time_varying_array(20, 12)
    ser = ArraySeries(arr)
    lo, hi = ser.value_range(steps=12, voxels=10**9)
    assert (lo, hi) == (float(arr.min()), float(arr.max()))
    slo, shi = ser.value_range(steps=4, voxels=1000)
    assert slo >= lo and shi <= hi and (shi - slo) > 0.8 * (hi - lo)
    np.save(tmp_path / "a.npy", np.zeros((4, 5, 6), np.float32))
    np.save(tmp_path / "b.npy", np.zeros((4, 5, 7), np.float32))
    with pytest.raises(diaphane.DataError, match="b.npy: dims"):
        open_series([tmp_path / "a.npy", tmp_path / "b.npy"])
    with pytest.raises(diaphane.DataError, match="no file matches"):
        open_series(str(tmp_path / "nothing*.npy"))


def test_group_choice_model():
    comm_res = run_threads(2, lambda c: ts.choose_groups(c, ArraySeries(diaphane.datasets.time_varying_array(32, 8)),
                                                         diaphane.Camera((0, -6, 0), (0, 0, 0)),
                                                         diaphane.TransferFunction.preset("viridis", (0, 1)), 64, 64))
    probe = comm_res[0]
    assert probe["choice"] in (1, 2)
    assert {c["groups"] for c in probe["candidates"]} == {1, 2}
    for c in probe["candidates"]:
        assert c["predicted_overall"] >= c["predicted_startup"] > 0


def run_cli(*args, cwd=None):
    r = subprocess.run([sys.executable, "-m", "diaphane", *map(str, args)], capture_output=True, text=True,
                       cwd=cwd, timeout=300)
    return r.returncode, r.stdout, r.stderr


def test_animate_writes_a_png_sequence(tmp_path):
    out = tmp_path / "frames"
    rc, so, se = run_cli("animate", "--demo", "time-varying", "--demo-size", 24, "--demo-steps", 5, "-o", out,
                         "--size", "48x40", "--orbit", 90, "--ranks", 2, "--groups", 2, "--json", tmp_path / "m.json")
    assert rc == 0, se
    assert sorted(os.listdir(out)) == [f"frame_{t:05d}.png" for t in range(5)]
    m = json.loads((tmp_path / "m.json").read_text())
    assert m["summary"]["frames"] == 5 and m["summary"]["overall"] > 0
    rc, so, se = run_cli("animate", "--demo", "time-varying", "--demo-size", 24, "--demo-steps", 5, "-o", out)
    assert rc == 2 and "--overwrite" in se and "Traceback" not in se
    rc, so, se = run_cli("animate", "--demo", "marschner-lobb", "-o", tmp_path / "x")
    assert rc == 2 and "time series" in se


def test_animate_video_needs_imageio_ffmpeg(tmp_path):
    try:
        import imageio_ffmpeg  # noqa: F401
        pytest.skip("imageio-ffmpeg is installed: the error path cannot be shown")
    except ImportError:
        pass
    rc, so, se = run_cli("animate", "--demo", "time-varying", "--demo-size", 16, "--demo-steps", 2, "-o",
                         tmp_path / "a.mp4")
    assert rc == 2 and "imageio-ffmpeg" in se


def test_read_brick_equals_read_for_every_mapped_layout(tmp_path):
    """Ranks read bricks with plain file reads; the result is the sub-box, whatever
    the byte order or time axis."""
    import json as _json
    rng = np.random.default_rng(0)
    a = rng.integers(0, 60000, (2, 9, 8, 7)).astype(np.uint16)
    np.save(tmp_path / "s.npy", a)
    (tmp_path / "b.raw").write_bytes(a[1].astype(">u2").tobytes())
    (tmp_path / "b.json").write_text(_json.dumps({"dims": [7, 8, 9], "dtype": "uint16", "byte_order": "big"}))
    from diaphane.io import open_source
    box = ((1, 6), (2, 8), (3, 9))
    for src, t, want in ((open_source(tmp_path / "s.npy"), 1, a[1]), (open_source(tmp_path / "b.raw"), 0, a[1])):
        got = src.read_brick(box, t)
        assert got.dtype == np.uint16 and got.flags.c_contiguous
        assert np.array_equal(got, want[3:9, 2:8, 1:6]), src


@pytest.mark.mpi
def test_animate_under_mpiexec_equals_one_process(tmp_path):
    exe = os.path.join(os.path.dirname(sys.executable), "mpiexec")
    try:
        import mpi4py  # noqa: F401
    except ImportError:
        pytest.skip("mpi4py is not installed")
    if not os.path.exists(exe):
        pytest.skip("no mpiexec next to the interpreter")
    args = ["animate", "--demo", "time-varying", "--demo-size", 24, "--demo-steps", 6, "--size", "40x32"]
    rc, so, se = run_cli(*args, "-o", tmp_path / "one")
    assert rc == 0, se
    for groups, parallel in (("1", "sort-last"), ("2", "sort-first"), ("4", "sort-last"), ("auto", "sort-last")):
        out = tmp_path / f"g{groups}{parallel}"
        r = subprocess.run([exe, "-n", "4", sys.executable, "-m", "diaphane", *map(str, args), "-o", str(out),
                            "--groups", groups, "--parallel", parallel], capture_output=True, text=True,
                           timeout=300, env=dict(os.environ, RAYON_NUM_THREADS="1"))
        assert r.returncode == 0, r.stderr
        for t in range(6):
            name = f"frame_{t:05d}.png"
            # the same pixels (the PNG bytes differ: each rank deflates its own band)
            got, want = (_native.decode_png((d / name).read_bytes()) for d in (out, tmp_path / "one"))
            assert np.array_equal(got, want), (groups, parallel, t)

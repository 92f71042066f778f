"""View-dependent dynamic balancing of sort-last: the kd planes follow the cost
(zoom-in, orbit, a transfer-function change, a slower rank), automatically,
without changing a pixel."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

import diaphane
from conftest import MPIEXEC, mpi_missing, smooth_field
from diaphane.decompose.dynamic import box_difference
from diaphane.drivers import open_driver
from diaphane.io import open_source
from diaphane.model.paths import ZOOM_MOVING, camera_path
from diaphane.transport import run_threads

HERE = os.path.dirname(os.path.abspath(__file__))
W = H = 96


def slab():
    """A flat slab (128 x 128 x 12) seen from high above: zooming into one
    corner puts most of the work on one of the four column bricks."""
    return diaphane.Volume(smooth_field((128, 128, 12)))


def scenes_along(vol, path, tf=None, still=0):
    tf = tf or diaphane.TransferFunction.preset("viridis", vol.value_range, "ramp", 0.2)
    cams = camera_path(path, vol, diaphane.Camera.fit(vol, 30, 80))
    cams += [cams[-1]] * still
    return [diaphane.Scene(c, tf, W, H, early_termination=None) for c in cams]


def run(vol_or_source, scenes, n=4, **options):
    def body(comm):
        with open_driver(comm, vol_or_source, "sort-last", balance_cost="samples", **options) as d:
            images = d.frames(scenes)
            return images, d.records
    out = run_threads(n, body)
    return out[0][0], [rec for rec in out[0][1]], [o[1] for o in out]


@pytest.fixture(scope="module")
def zoom():
    vol = slab()
    scenes = scenes_along(vol, "zoom-in")
    static = run(vol, scenes, balance="static")
    dynamic = run(vol, scenes, balance="dynamic")
    return vol, scenes, static, dynamic


def test_zooming_in_unbalances_static_and_dynamic_follows(zoom):
    vol, scenes, (_, s_recs, _), (_, d_recs, _) = zoom
    imb_static = [r["imbalance_samples"] for r in s_recs]
    imb_dynamic = [r["imbalance_samples"] for r in d_recs]
    assert imb_static[-1] >= 2.5, imb_static
    after = imb_dynamic[ZOOM_MOVING:ZOOM_MOVING + 5]
    assert min(after) <= 1.3 and imb_dynamic[-1] <= 1.3, imb_dynamic
    assert all(r["balance"] == "static" and not r.get("moved") for r in s_recs)
    assert any(r["moved"] for r in d_recs)


def test_every_balanced_frame_is_the_single_process_image(zoom):
    vol, scenes, (s_imgs, _, _), (d_imgs, _, _) = zoom
    for s, a, b in zip(scenes, s_imgs, d_imgs):
        ref = diaphane.render(vol, scene=s)
        assert np.abs(a.rgba - ref.rgba).max() <= 1e-5
        assert np.abs(b.rgba - ref.rgba).max() <= 1e-5


def test_planes_stop_moving_when_the_camera_stops():
    vol = slab()
    orbit = scenes_along(vol, "orbit", still=8)
    _, recs, _ = run(vol, orbit, balance="dynamic")
    moved = [i for i, r in enumerate(recs) if r["moved"]]
    stop = len(orbit) - 8  # the first still frame
    assert not [i for i in moved if i >= stop + 3], moved


def test_a_transfer_function_change_moves_the_planes_at_once():
    """Values above 0.5 only in the high corner octant: a transfer function that
    makes only them opaque must move the planes before the first frame that
    renders with it (from the predicted cost, not a measurement)."""
    a = smooth_field((128, 128, 12)) * 0.5
    a[6:, 64:, 64:] += 0.5
    vol = diaphane.Volume(a)
    every = diaphane.TransferFunction.preset("viridis", (0.0, 1.0), "flat", 0.05)
    corner = diaphane.TransferFunction(colors=[(0, 1, 1, 1), (1, 1, 1, 1)],
                                       opacities=[(0.0, 0.0), (0.55, 0.0), (0.6, 0.2), (1.0, 0.2)])
    cam = diaphane.Camera.fit(vol, 30, 80)
    scenes = [diaphane.Scene(cam, every, W, H, early_termination=None)] * 6 + \
             [diaphane.Scene(cam, corner, W, H, early_termination=None)] * 2
    imgs, recs, _ = run(vol, scenes, balance="dynamic")
    _, fixed, _ = run(vol, scenes, balance="static")
    assert not any(r["moved"] for r in recs[3:6]), "settled under the first transfer function"
    assert recs[6]["moved"], "the new transfer function moved the planes before its first frame"
    assert recs[6]["imbalance_samples"] < 0.6 * fixed[6]["imbalance_samples"], (recs[6], fixed[6])
    for s, img in zip(scenes[5:], imgs[5:]):
        assert np.abs(img.rgba - diaphane.render(vol, scene=s).rgba).max() <= 1e-5


def test_a_slower_rank_gets_a_smaller_brick():
    vol = diaphane.datasets.marschner_lobb(48)
    tf = diaphane.TransferFunction.preset("viridis", vol.value_range, "ramp", 0.2)
    scenes = [diaphane.Scene(diaphane.Camera.fit(vol, 30, 20), tf, 64, 64)] * 8

    def body(comm):
        with open_driver(comm, vol, "sort-last", balance="dynamic", balance_cost="time", slow={1: 3.0},
                         threads=1) as d:
            d.frames(scenes)
            return d.records[-1]["brick_voxels"]

    fast, slow = run_threads(2, body)
    assert slow < 0.7 * fast, (fast, slow)


def test_ranks_read_only_the_slabs_they_gain(tmp_path):
    arr = smooth_field((128, 128, 12))
    np.save(tmp_path / "v.npy", arr)
    src = open_source(tmp_path / "v.npy")
    vol = diaphane.Volume(arr)
    scenes = scenes_along(vol, "zoom-in")
    imgs, _, per_rank = run(src, scenes, balance="dynamic")
    brick_bytes = 64 * 64 * 12 * 4
    moved = [r["bytes_moved"] for recs in per_rank for r in recs]
    assert max(moved) > 0 and max(moved) < brick_bytes / 2, max(moved)
    for s, img in zip(scenes[::4], imgs[::4]):
        assert np.abs(img.rgba - diaphane.render(vol, scene=s).rgba).max() <= 1e-5


def test_box_difference_covers_exactly_the_gain():
    new, old = ((2, 10), (0, 6), (1, 5)), ((4, 12), (0, 6), (0, 3))
    parts = box_difference(new, old)
    cover = np.zeros((12, 6, 5), int)
    for (x0, x1), (y0, y1), (z0, z1) in parts:
        cover[x0:x1, y0:y1, z0:z1] += 1
    want = np.zeros_like(cover)
    want[2:10, 0:6, 1:5] = 1
    want[4:10, 0:6, 1:3] = 0
    assert np.array_equal(cover, want)


def cli(*args):
    r = subprocess.run([sys.executable, "-m", "diaphane", *map(str, args)], capture_output=True, text=True,
                       timeout=300)
    return r.returncode, r.stdout, r.stderr


def test_the_bench_reproduces_the_zoom_experiment_and_bad_options_are_one_line(tmp_path):
    rc, so, se = cli("bench", "--parallel", "sort-last", "--ranks", 4, "--camera-path", "zoom-in",
                     "--volume-size", 40, "--sizes", "48x48", "--balance-cost", "samples", "--plot",
                     tmp_path / "b.svg", "--telemetry", tmp_path / "b.jsonl")
    assert rc == 0, se
    assert "static" in so and "dynamic" in so and (tmp_path / "b.svg").read_text().startswith("<svg")
    from diaphane.telemetry import read_jsonl
    lines = read_jsonl(tmp_path / "b.jsonl")
    assert {line["balance"] for line in lines} == {"static", "dynamic"}
    assert all("brick" in line and "imbalance" in line for line in lines)
    for args, words in ((("--balance", "sideways"), "--balance"), (("--camera-path", "spiral"), "spiral")):
        rc, so, se = cli("bench", "--parallel", "sort-last", "--ranks", 2, *args)
        assert rc == 2 and words in se and "Traceback" not in se and len(se.strip().splitlines()) == 1, se


@pytest.mark.mpi
@pytest.mark.skipif(mpi_missing() is not None, reason=str(mpi_missing()))
def test_zoom_in_balances_under_mpiexec():
    r = subprocess.run([MPIEXEC, "-n", "4", sys.executable, os.path.join(HERE, "mpi", "balance_check.py")],
                       capture_output=True, text=True, timeout=300, env=dict(os.environ, RAYON_NUM_THREADS="1"))
    assert r.returncode == 0, r.stderr[-3000:]
    out = dict(line.split("=", 1) for line in r.stdout.split() if "=" in line)
    assert float(out["static_last"]) >= 2.5 and float(out["dynamic_after"]) <= 1.3, out
    assert float(out["max_error"]) <= 1e-5, out

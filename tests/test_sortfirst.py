"""Sort-first (image-parallel) rendering with in-process ranks: every scheme and
work division gives exactly the single-process frames, in order; the balancer
gives a slowed worker its share; frames in flight hide network latency; a
worker that stops answering is replaced."""

from __future__ import annotations

import time

import numpy as np
import pytest

import diaphane
from diaphane.drivers import sortfirst as sf
from diaphane.decompose.balance import Balancer, equal_strips
from diaphane.parallel.comm import run_threads

from conftest import smooth_field


def scene():
    vol = diaphane.Volume(smooth_field((40, 34, 28), seed=6), spacing=(1, 1, 1.3))
    tf = diaphane.TransferFunction.preset("viridis", vol.value_range, "ramp", 0.3)
    cams = sf.orbit(diaphane.Camera.fit(vol, 20, 25), 5)
    return vol, tf, cams


@pytest.mark.parametrize("n", [2, 3, 4])
@pytest.mark.parametrize("mode", sf.MODES)
@pytest.mark.parametrize("scheme", list(sf.SCHEMES))
def test_frames_equal_the_single_process_render(scheme, mode, n):
    vol, tf, cams = scene()
    for method in ("composite", "mip"):
        jobs = [diaphane.Scene(c, tf, 61, 47, method=method, shading=method == "composite") for c in cams]
        refs = [diaphane.render(vol, j.camera, tf, 61, 47, method=method, shading=j.shading) for j in jobs]
        imgs = run_threads(n, sf.render_sort_first, vol, jobs, scheme=scheme, mode=mode, tile=(16, 12))[0]
        assert len(imgs) == len(jobs)
        for i, (a, b) in enumerate(zip(imgs, refs)):
            assert np.array_equal(a.rgba, b.rgba), (scheme, mode, n, method, i)
            assert a.stats["sort_first"]["frame"] == i


def test_one_rank_renders_locally():
    vol, tf, cams = scene()
    jobs = [diaphane.Scene(c, tf, 32, 24) for c in cams[:2]]
    imgs = run_threads(1, sf.render_sort_first, vol, jobs)[0]
    assert np.array_equal(imgs[1].rgba, diaphane.render(vol, cams[1], tf, 32, 24).rgba)


def uniform_scene(size):
    """Rows of equal cost: an orthographic view of a constant slab filling the image."""
    vol = diaphane.Volume(np.full((40, 40, 40), 0.5, np.float32))
    tf = diaphane.TransferFunction(colors=[(0, 1, 1, 1), (1, 1, 1, 1)], opacities=[(0, 0.01), (1, 0.01)])
    c = vol.center
    cam = diaphane.Camera((c[0], c[1] - 100, c[2]), c, (0, 0, 1), projection="orthographic", view_height=38)
    return vol, [diaphane.Scene(cam, tf, size, size, early_termination=None, step=0.5) for _ in range(26)]


def shares(console, slow_rank):
    out = []
    for rec in console.records:
        sp = rec["share_pixels"]
        normal = np.mean([v for k, v in sp.items() if k != slow_rank])
        out.append(sp[slow_rank] / normal)
    return out


@pytest.mark.parametrize("alpha, frames", [(0.9, 25), (0.7, 10)])
def test_a_slowed_worker_gets_a_third_of_a_normal_share(alpha, frames):
    """Worker rank 2 is 3× slower (a cost model of 2e-7 s per sample dominates the
    real render, so the 2-core test machine's noise does not decide the result):
    its share must come within 20% of 1/3 of a normal worker's, and stay there.
    160 rows: one row is about 6% of the slowed worker's share."""
    vol, jobs = uniform_scene(160)
    run_threads(4, sf.render_sort_first, vol, jobs, scheme="preassign", mode="strips", slow={2: 3.0},
                threads=1, alpha=alpha, sleep_per_sample=2e-7)
    ratio = shares(sf.render_sort_first.last_console, 2)
    assert ratio[0] == pytest.approx(1.0, abs=0.05)
    within = [abs(r / (1 / 3) - 1) <= 0.2 for r in ratio]
    assert all(within[frames:]), (frames, " ".join(f"{r:.3f}" for r in ratio))
    assert within[frames - 1] or within[frames - 2], [round(r, 3) for r in ratio]


def test_balancing_moves_the_strips_and_static_strips_stay_equal():
    """With a worker 3× slower, balancing gives it about a third of a normal
    worker's rows from the first frames on, while ``balance=False`` keeps equal
    strips in every frame.  (What that buys in frame time is measured by
    benches/bench_sortfirst.py's heterogeneous run, not asserted here.)"""
    vol, jobs = uniform_scene(96)
    ratios = {}
    for balance in (True, False):
        run_threads(4, sf.render_sort_first, vol, jobs[:16], scheme="pipelined", mode="strips", slow={2: 3.0},
                    threads=1, alpha=0.7, balance=balance, sleep_per_sample=1e-7)
        ratios[balance] = shares(sf.render_sort_first.last_console, 2)
    assert all(r == pytest.approx(1.0, abs=0.05) for r in ratios[False]), ratios[False]
    assert all(abs(r / (1 / 3) - 1) <= 0.25 for r in ratios[True][-6:]), ratios[True]


def _most_frames_open(records) -> int:
    """The most frames the console had open at once (opened, not yet finished)."""
    events = sorted([(r["opened"], 1) for r in records] + [(r["finished"], -1) for r in records],
                    key=lambda e: (e[0], e[1]))
    most = now = 0
    for _, d in events:
        now += d
        most = max(most, now)
    return most


def test_pipelining_keeps_frames_in_flight_and_in_order():
    """A 36-frame orbit with a 20 ms delay on every message: all frames arrive
    complete and in order, and the pipelined scheme keeps k = 3 frames in flight
    at once (the simple scheme one), which is how it hides the latency (the
    frame rates are benches/bench_sortfirst.py's latency run, not asserted here)."""
    vol = diaphane.datasets.marschner_lobb(48)
    tf = diaphane.TransferFunction.preset("magma", vol.value_range, "bands", 0.6)
    jobs = [diaphane.Scene(c, tf, 64, 64) for c in sf.orbit(diaphane.Camera.fit(vol), 36)]
    refs = {0: diaphane.render(vol, jobs[0].camera, tf, 64, 64), 35: diaphane.render(vol, jobs[35].camera, tf, 64, 64)}
    in_flight = {}
    for scheme, k in (("simple", 1), ("pipelined", 3)):
        out = run_threads(3, sf.render_sort_first, vol, jobs, scheme=scheme, mode="strips", frames_in_flight=k,
                          threads=1, latency=0.02)
        imgs = out[0]
        delivered = [img.stats["sort_first"]["frame"] for img in imgs]
        assert delivered == list(range(36))
        for i, ref in refs.items():
            assert np.array_equal(imgs[i].rgba, ref.rgba)
        in_flight[scheme] = _most_frames_open(sf.render_sort_first.last_console.records)
    assert in_flight == {"simple": 1, "pipelined": 3}, in_flight


@pytest.mark.parametrize("mode", sf.MODES)
def test_a_worker_that_stops_answering_is_replaced(mode):
    vol, tf, cams = scene()
    jobs = [diaphane.Scene(c, tf, 48, 40) for c in sf.orbit(cams[0], 8)]
    refs = [diaphane.render(vol, j.camera, tf, 48, 40) for j in jobs]
    t0 = time.perf_counter()
    out = run_threads(4, sf.render_sort_first, vol, jobs, scheme="preassign", mode=mode, die_after={2: 3},
                      worker_timeout=1.0, tile=(16, 16))
    assert time.perf_counter() - t0 < 30
    imgs = out[0]
    assert len(imgs) == len(jobs)
    for a, b in zip(imgs, refs):
        assert np.array_equal(a.rgba, b.rgba)
    events = sf.render_sort_first.last_console.events
    assert any("worker rank 2" in e and "reassigned" in e for e in events), events


def test_balancer_math():
    b = Balancer(3, alpha=0.5)
    assert np.allclose(b.p, 1 / 3)
    b.update([100, 100, 100], [1.0, 3.0, 1.0])  # rank in the middle is 3x slower
    r = np.array([1, 1 / 3, 1]) / (7 / 3)
    assert np.allclose(b.p, 0.5 / 3 + 0.5 * r)
    strips = b.cut(70)
    assert strips[0][0] == 0 and strips[-1][1] == 70
    sizes = [y1 - y0 for y0, y1 in strips]
    assert sizes[1] < sizes[0] and abs(sum(sizes) - 70) == 0
    # a costly band of rows gets fewer rows
    cost = np.ones(60)
    cost[:20] = 5.0
    b2 = Balancer(2)
    (a0, a1), (b0, b1) = b2.cut(60, cost)
    assert a1 - a0 < b1 - b0
    assert equal_strips(10, 3) == [(0, 3), (3, 6), (6, 10)]

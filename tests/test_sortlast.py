"""Sort-last rendering with in-process ranks: every strategy at every rank count
equals the single-process render; traffic matches the textbook; empty ranks
cost nothing; failures and disagreements end the run with the rank named.

Tolerance 1e-5 as in test_split.py: only the order of float32 operations differs.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

import diaphane
from diaphane.errors import ParallelError
from diaphane.parallel.comm import run_threads
from diaphane.composite import NAMES, STRATEGIES, choose, resolve
from diaphane.parallel.sortlast import SortLastRenderer, render_sort_last
from diaphane.composite.traffic import simulate, textbook

from conftest import save_comparison, smooth_field

W, H = 37, 29
RANKS = [1, 2, 3, 4, 5, 7, 8]


def make_volume():
    return diaphane.Volume(smooth_field((17, 15, 13), seed=8), spacing=(0.9, 1.0, 1.2), origin=(-3, 1, 2))


def tf_for(vol):
    lo, hi = vol.value_range
    w = hi - lo
    return diaphane.TransferFunction(
        colors=[(lo, 0.1, 0.3, 0.9), (lo + 0.5 * w, 0.9, 0.9, 0.2), (hi, 0.9, 0.1, 0.1)],
        opacities=[(lo, 0.0), (lo + 0.3 * w, 0.05), (lo + 0.6 * w, 0.35), (hi, 0.15)], domain=(lo, hi))


def cameras(vol):
    c = np.array(vol.center)
    d = vol.diagonal
    cams = {}
    for name, v in {"front": (0.2, -1, 0.3), "back": (-0.3, 1, -0.2), "left": (-1, 0.2, 0.4),
                    "right": (1, -0.1, -0.3), "top": (0.1, 0.2, 1), "below": (0.3, -0.2, -1)}.items():
        v = np.array(v, float) / np.linalg.norm(v)
        up = (0, 1, 0) if name in ("top", "below") else (0, 0, 1)
        cams[name] = diaphane.Camera(tuple(c + 1.7 * d * v), tuple(c), up, fov=35.0)
    cams["inside"] = diaphane.Camera(tuple(c + np.array([0.7, -0.9, 0.3])), tuple(c + np.array([-3, 2, -1])),
                                     (0, 0, 1), fov=80.0)
    lo, hi = vol.bounds
    cams["ortho-z"] = diaphane.Camera((c[0], c[1], hi[2] + 3), tuple(c), (0, 1, 0), projection="orthographic",
                                      view_height=1.2 * (hi[1] - lo[1]))
    cams["ortho-oblique"] = diaphane.Camera(tuple(c + d * np.array([0.6, -0.6, 0.5])), tuple(c), (0, 0, 1),
                                            projection="orthographic", view_height=1.1 * d)
    return cams


@pytest.fixture(scope="module")
def scene():
    vol = make_volume()
    tf = tf_for(vol)
    cams = cameras(vol)
    refs = {(cn, m): diaphane.render(vol, cam, tf, W, H, method=m, early_termination=None)
            for cn, cam in cams.items() for m in ("composite", "mip")}
    return vol, tf, cams, refs


@pytest.mark.parametrize("n", RANKS)
@pytest.mark.parametrize("strategy", list(STRATEGIES))
def test_parallel_equals_serial(strategy, n, scene, artifacts):
    vol, tf, cams, refs = scene

    def body(comm):
        r = SortLastRenderer(comm, vol)
        out = {}
        for cn, cam in cams.items():
            for m in ("composite", "mip"):
                out[(cn, m)] = r.render(cam, tf, W, H, strategy=strategy, method=m, early_termination=None)
        return out

    images = run_threads(n, body)[0]
    for key, img in images.items():
        ref = refs[key]
        err = float(np.abs(img.rgba - ref.rgba).max())
        if err > 1e-5:
            folder = save_comparison(artifacts, f"{strategy}-{n}-{key[0]}-{key[1]}", img.rgba, ref.rgba)
            raise AssertionError(f"{strategy} N={n} {key}: max difference {err:.3g} (images in {folder})")
        if key[1] == "mip":
            assert np.array_equal(np.isnan(img.scalar), np.isnan(ref.scalar))
        # the display rank's bounding rectangle of the final image: that of its non-empty pixels
        ys, xs = np.nonzero(img.rgba[..., 3] > 0)
        want = (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1) if ys.size else None
        assert img.bbox == want == ref.bbox, (strategy, n, key, img.bbox, want, ref.bbox)


@pytest.mark.parametrize("strategy", list(STRATEGIES))
def test_every_method_and_the_grid_split(strategy, scene):
    vol, tf, cams, _ = scene
    cam = cams["front"]
    for method in diaphane.method_names():
        ref = diaphane.render(vol, cam, tf, W, H, method=method, shading=True, early_termination=None)
        for split in ("kd", "grid"):
            img = run_threads(6, lambda c: render_sort_last(c, vol, cam, tf, W, H, strategy=strategy,
                                                            method=method, shading=True, early_termination=None,
                                                            split=split))[0]
            assert np.abs(img.rgba - ref.rgba).max() <= 1e-5, (method, split)


def test_weighted_split_and_non_zero_root(scene):
    vol, tf, cams, refs = scene
    for root in (0, 2):
        imgs = run_threads(4, lambda c: render_sort_last(c, vol, cams["left"], tf, W, H, strategy="radix-k",
                                                         early_termination=None, weights=[1, 3, 1, 2], root=root))
        assert all(img is None for r, img in enumerate(imgs) if r != root)
        assert np.abs(imgs[root].rgba - refs[("left", "composite")].rgba).max() <= 1e-5


def test_default_transfer_function_is_global(scene):
    vol, _, cams, _ = scene
    ref = diaphane.render(vol, cams["front"], None, W, H, early_termination=None)
    img = run_threads(5, lambda c: render_sort_last(c, vol, cams["front"], None, W, H, early_termination=None))[0]
    assert np.abs(img.rgba - ref.rgba).max() <= 1e-5


@pytest.mark.parametrize("strategy", list(STRATEGIES))
def test_traffic_matches_the_textbook(strategy):
    """Deterministic counts from the in-process communicator (dense transfers of a
    32×512 image; payload bytes of the busiest rank, messages, rounds)."""
    for n in (2, 3, 4, 5, 7, 8, 16, 64, 256):
        got = simulate(strategy, n)
        want = textbook(strategy, n)
        assert got["busiest_recv_bytes"] / got["image_bytes"] == pytest.approx(want["busiest_images"], rel=0.02), n
        assert got["messages"] == want["messages"], n
        assert got["rounds"] == want["rounds"], n
        if strategy == "binary-swap":
            assert got["idle_ranks"] == n - (1 << (n.bit_length() - 1))
        else:
            assert got["idle_ranks"] == 0


def _random_frame(n: int, seed: int, size=(64, 48)):
    """Rectangles (some empty, some off to one side) and a shuffled visibility order."""
    rng = np.random.default_rng(seed)
    rects = []
    for _ in range(n):
        if rng.random() < 0.2:
            rects.append((0, 0, 0, 0))
            continue
        x0, y0 = int(rng.integers(0, size[0] - 1)), int(rng.integers(0, size[1] - 1))
        rects.append((x0, y0, int(rng.integers(x0 + 1, size[0] + 1)), int(rng.integers(y0 + 1, size[1] + 1))))
    return rects, [int(r) for r in rng.permutation(n)], size


@pytest.mark.parametrize("strategy", list(STRATEGIES))
def test_a_ranks_own_plan_is_its_part_of_the_whole_plan(strategy):
    """``plan(..., rank=r)`` (what each rank builds per frame) holds exactly rank r's
    sends, receives, merges, regions and spans of the full plan, in the same order,
    and every rank's pieces; asking it about another rank's transfers is an error."""
    for n in (1, 2, 3, 4, 5, 6, 7, 8, 9, 12, 16, 17, 24, 27, 64, 100):
        for seed in range(2):
            rects, order, size = _random_frame(n, 100 * n + seed)
            opts = [{}] + ([{"root": n - 1}] if strategy == "serial" else []) + \
                ([{"full": True, "align": 16}] if strategy == "direct-send" else []) + \
                ([{"k": 3}] if strategy == "radix-k" else []) + \
                ([{"factors": [2, 3, 4]}] if strategy == "radix-k" and n == 24 else [])
            for o in opts:
                whole = STRATEGIES[strategy].plan(rects, order, size, **o)
                assert whole.rank is None
                for r in range(n):
                    mine = STRATEGIES[strategy].plan(rects, order, size, rank=r, **o)
                    assert mine.rank == r and len(mine.rounds) == len(whole.rounds), (n, r)
                    assert (mine.pieces, mine.start, mine.order, mine.notes) == \
                        (whole.pieces, whole.start, whole.order, whole.notes), (n, r)
                    for a, b in zip(mine.rounds, whole.rounds):
                        assert a.sends(r) == b.sends(r) and a.receives(r) == b.receives(r), (n, r, o)
                        assert a.expect.get(r) == b.expect.get(r), (n, r, o)
                        assert a.keep.get(r) == b.keep.get(r) and a.span.get(r) == b.span.get(r), (n, r, o)
                    if n > 1 and mine.rounds:
                        with pytest.raises(ValueError, match=f"built for rank {r}"):
                            mine.rounds[0].sends((r + 1) % n)
    with pytest.raises(ValueError, match="rank 5"):
        STRATEGIES[strategy].plan([(0, 0, 4, 4)] * 3, [0, 1, 2], (8, 8), rank=5)


@pytest.mark.parametrize("strategy", list(STRATEGIES))
def test_the_final_pieces_tile_the_start_region(strategy):
    """Every pixel of a plan's start region lies in exactly one rank's final piece,
    and no piece reaches outside the image: the display rank copies each piece
    into a new frame without blending (``gather``), which is only right when no
    two pieces overlap."""
    for n in (1, 2, 3, 4, 5, 7, 8, 9, 12, 16, 17, 27, 64):
        for seed in range(3):
            rects, order, size = _random_frame(n, 7 * n + seed)
            opts = [{}] + ([{"full": True, "align": 16}] if strategy == "direct-send" else []) + \
                ([{"k": 3}] if strategy == "radix-k" else [])
            for o in opts:
                plan = STRATEGIES[strategy].plan(rects, order, size, **o)
                cover = np.zeros((size[1], size[0]), np.int32)
                for r, (x0, y0, x1, y1) in plan.pieces.items():
                    if x1 <= x0 or y1 <= y0:
                        continue
                    assert 0 <= x0 and 0 <= y0 and x1 <= size[0] and y1 <= size[1], (n, r, o)
                    cover[y0:y1, x0:x1] += 1
                assert cover.max() <= 1, f"{strategy} n={n} {o}: pieces overlap"
                x0, y0, x1, y1 = plan.start
                if x1 > x0 and y1 > y0:
                    assert (cover[y0:y1, x0:x1] == 1).all(), f"{strategy} n={n} {o}: a pixel of the start has no piece"


def test_a_still_view_reuses_its_plan_and_a_moved_one_does_not(scene):
    """The driver keeps the last plan while its inputs repeat: the same plan object
    for a second frame of the same view (and the same image), a new one when the
    camera moves, the strategy changes or its options do."""
    vol, tf, cams, _ = scene
    cam = next(iter(cams.values()))
    moved = cam.orbit(40, 10)

    def body(comm):
        r = SortLastRenderer(comm, vol)
        out = []
        for c, strat, opts in ((cam, "radix-k", None), (cam, "radix-k", None), (moved, "radix-k", None),
                               (moved, "binary-swap", None), (moved, "radix-k", {"factors": [3]})):
            img = r.render(c, tf, 48, 40, strategy=strat, options=opts, early_termination=None)
            out.append((r._plan_cache[1], None if img is None else img.rgba.copy()))
        return out

    for rank, frames in enumerate(run_threads(3, body)):
        plans = [p for p, _ in frames]
        assert plans[1] is plans[0], rank
        assert all(plans[i] is not plans[i - 1] for i in (2, 3, 4)), rank
        assert plans[4].rank == rank
        if rank == 0:
            assert np.array_equal(frames[0][1], frames[1][1])
            ref = diaphane.render(vol, moved, tf, 48, 40, early_termination=None)
            for _, img in frames[2:]:
                assert np.abs(img - ref.rgba).max() <= 1e-5


def test_a_rounds_pieces_merge_to_the_same_bits_in_any_arrival_order():
    """Two pieces in front and two behind a rank's own span: every order of
    arrival gives the same image bit for bit (the fixed sequence), equal within
    rounding to blending all five front to back; a piece nobody expects, or one
    that does not adjoin, is refused by name."""
    import itertools
    from diaphane.composite.blend import blend_into, empty_partial
    from diaphane.composite.execute import OrderedMerge
    from diaphane.model.image import Partial
    rng = np.random.default_rng(3)

    def piece(seed):
        a = rng.uniform(0.05, 0.95, (6, 5, 1)).astype(np.float32)
        rgb = rng.random((6, 5, 3)).astype(np.float32) * a
        return Partial("composite", "color", (0, 0, 5, 6), (5, 6), None, rgba=np.concatenate([rgb, a], axis=2))

    own = piece(0)
    spans = {(0, 1): piece(1), (1, 2): piece(2), (3, 4): piece(3), (4, 5): piece(4)}
    expect = [(i, sp) for i, sp in enumerate(spans)]
    results = set()
    for order in itertools.permutations(spans):
        img = empty_partial("composite", (5, 6))
        blend_into(img, own, src_in_front=False)
        m = OrderedMerge(img, (2, 3), expect)
        for sp in order:
            m.add(spans[sp], sp)
        assert m.span == (0, 5)
        results.add(img.rgba.tobytes())
    assert len(results) == 1
    ref = empty_partial("composite", (5, 6))
    for p in (spans[(0, 1)], spans[(1, 2)], own, spans[(3, 4)], spans[(4, 5)]):
        blend_into(ref, p, src_in_front=False)
    assert np.abs(np.frombuffer(results.pop(), np.float32).reshape(6, 5, 4) - ref.rgba).max() <= 1e-6
    with pytest.raises(ParallelError, match=r"span \(5, 6\) was not expected"):
        OrderedMerge(None, (2, 3), expect).add(None, (5, 6))
    with pytest.raises(ParallelError, match="overlap"):
        OrderedMerge(None, (2, 4), expect)
    with pytest.raises(ParallelError, match="does not adjoin"):
        gap = OrderedMerge(None, (2, 3), [(0, (4, 5))])
        gap.add(None, (4, 5))


def test_empty_ranks_send_nothing_and_nobody_waits(scene):
    """Zoomed into one corner, most bricks project outside the image: their ranks
    send no byte in any strategy, and the result is still exact."""
    vol, tf, _, _ = scene
    lo, hi = vol.bounds
    corner = np.array(lo) + 0.15 * (np.array(hi) - np.array(lo))
    cam = diaphane.Camera(tuple(corner + np.array([0, -6, 0])), tuple(corner), (0, 0, 1), fov=12.0)
    ref = diaphane.render(vol, cam, tf, W, H, early_termination=None)
    for strategy in STRATEGIES:
        def body(comm):
            r = SortLastRenderer(comm, vol)
            img = r.render(cam, tf, W, H, strategy=strategy, early_termination=None)
            return img, r.records[-1]

        out = run_threads(8, body)
        img = out[0][0]
        assert np.abs(img.rgba - ref.rgba).max() <= 1e-5
        empty = [rec for _, rec in out if rec["active_pixels"] == 0 and rec["rank"] != 0]
        assert empty, "the scene must leave some ranks empty"
        for rec in empty:
            # nothing of its own to send: an empty rank only forwards what it received
            # (binary swap and tree pass accumulated images on); with nothing received it sends nothing
            assert rec["composite_bytes_sent"] <= rec["composite_bytes_recv"], (strategy, rec["rank"])
            if rec["composite_bytes_recv"] == 0:
                assert rec["composite_bytes_sent"] == 0, (strategy, rec["rank"])
    # and no plan has a transfer of nothing: nobody waits for an empty rank
    rects = [(0, 0, 10, 10), (0, 0, 0, 0), (5, 5, 20, 20), (0, 0, 0, 0), (30, 0, 40, 5)]
    for strategy in STRATEGIES:
        plan = STRATEGIES[strategy].plan(rects, [3, 1, 4, 0, 2], (40, 30))
        for rnd in plan.rounds:
            for t in rnd.transfers:
                assert t.rect[2] > t.rect[0] and t.rect[3] > t.rect[1]
                assert t.src not in (1, 3) or t.span != (plan.position(t.src), plan.position(t.src) + 1)


def test_sparse_partials_travel_run_length_coded(scene):
    vol, tf, cams, _ = scene
    cam = cams["front"]

    def body(comm, strategy):
        r = SortLastRenderer(comm, vol)
        r.render(cam, tf, 200, 160, strategy=strategy, early_termination=None)
        return r.records[-1]

    for strategy in ("serial", "direct-send"):
        recs = run_threads(4, body, strategy)
        sent = sum(r["bytes_sent"] for r in recs)
        dense = sum(r["active_pixels"] for r in recs) * 16
        assert sent < 3 * dense, "sparse partials must not travel as full dense rectangles"
        assert all(r["bytes_sent"] < 200 * 160 * 16 for r in recs)


def test_a_failing_rank_ends_the_run_with_its_name(scene):
    vol, tf, cams, _ = scene

    def body(comm):
        r = SortLastRenderer(comm, vol)
        if comm.rank == 2:
            raise RuntimeError("disk on fire")
        return r.render(cams["front"], tf, W, H, strategy="binary-swap")

    t0 = time.perf_counter()
    with pytest.raises(ParallelError, match="rank 2.*disk on fire"):
        run_threads(4, body)
    assert time.perf_counter() - t0 < 10


def test_ranks_that_disagree_are_named_before_rendering(scene):
    vol, tf, cams, _ = scene

    def body(comm):
        r = SortLastRenderer(comm, vol)
        cam = cams["front"].orbit(5, 0) if comm.rank == 3 else cams["front"]
        return r.render(cam, tf, W, H)

    with pytest.raises(ParallelError, match="rank 3 disagrees with rank 0 on camera"):
        run_threads(4, body)

    def body2(comm):
        r = SortLastRenderer(comm, vol)
        return r.render(cams["front"], tf, W, H, strategy="tree" if comm.rank == 1 else "serial")

    with pytest.raises(ParallelError, match="rank 1 disagrees with rank 0 on strategy"):
        run_threads(3, body2)


def test_auto_choice_and_unknown_strategy():
    assert choose(1, 512 * 512) == "serial"
    assert choose(2, 512 * 512) == "direct-send"
    assert choose(4, 512 * 512) in STRATEGIES
    assert "auto" in NAMES
    with pytest.raises(diaphane.SceneError, match="compositing strategy"):
        resolve("bogus", 4, 100)


def test_telemetry_records(scene):
    vol, tf, cams, _ = scene

    def body(comm):
        r = SortLastRenderer(comm, vol)
        r.render(cams["front"], tf, W, H, strategy="radix-k")
        return r.records[-1]

    recs = run_threads(3, body)
    for rec in recs:
        for key in ("frame", "rank", "read", "render", "composite", "wait", "total", "bytes_sent", "bytes_recv",
                    "samples", "active_pixels", "timeline"):
            assert key in rec
        assert rec["total"] >= rec["render"] >= 0
        assert {name for name, _, _ in rec["timeline"]} >= {"render", "composite", "gather"}

"""The simulator: message sizes are the wire encoder's, the schedules walk the
real plans and reproduce the in-process communicator's counted traffic byte for
byte at every N of the traffic tables (to 256), the SimGrid actors send exactly
those messages, and a small simulation gives times that follow the platform
(a faster network composites faster; a closed form for two ranks)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from diaphane.composite import STRATEGIES
from diaphane.composite.traffic import _partial, simulate as counted
from diaphane.errors import SceneError
from diaphane.model.image import Partial
from diaphane.simulate import model
from diaphane.simulate.actors import simgrid_reason
from diaphane.simulate.geometry import FrameGeometry, Opaque, chords, traffic_frame
from diaphane.simulate.schedule import build, plan_for
from diaphane.transport.threads import run_threads
from diaphane.transport.wire import _runs, encode, max_message_bytes, message_bytes

from conftest import mpi_missing

RANKS = (2, 3, 4, 5, 7, 8, 16, 64, 256)
needs_simgrid = pytest.mark.skipif(simgrid_reason() is not None, reason=simgrid_reason() or "")


@pytest.mark.parametrize("fill", [0.0, 0.1, 0.59, 0.61, 1.0])
@pytest.mark.parametrize("kind", ["color", "scalar"])
def test_message_bytes_is_what_the_encoder_writes(fill, kind):
    rng = np.random.default_rng(int(fill * 100))
    h, w = 23, 31
    mask = rng.random((h, w)) < fill
    if kind == "color":
        rgba = np.zeros((h, w, 4), np.float32)
        rgba[mask] = 0.5
        p = Partial("composite", "color", (0, 0, w, h), (w, h), None, rgba=rgba)
    else:
        p = Partial("mip", "scalar", (0, 0, w, h), (w, h), None, value=np.where(mask, 1.0, -np.inf).astype(np.float32),
                    count=mask.astype(np.uint32))
    rect = (3, 2, 29, 20)
    out = encode(p, rect, (0, 1), np.empty(max_message_bytes(rect, kind), np.uint8))
    sub = mask[2:20, 3:29].reshape(-1)
    assert out.nbytes == message_bytes(sub.size, int(sub.sum()), _runs(sub).size, kind)


def _thread_counts(strategy, n):
    """Per-rank counts of the compositing and the gather, by the in-process communicator."""
    rects, order = traffic_frame(n)
    plan = STRATEGIES[strategy].plan(rects, order, (32, 512))
    for rnd in plan.rounds:
        rnd.sends(0)
    from diaphane.composite import Scratch as S, execute, gather

    def body(comm):
        piece = execute(comm, plan, _partial(comm.rank, (32, 512)), S())
        before = comm.counters.snapshot()
        gather(comm, plan, piece, "composite", 0, S())
        return before, comm.counters.snapshot()

    return run_threads(n, body)


@pytest.mark.parametrize("strategy", list(STRATEGIES))
def test_schedules_reproduce_the_counted_traffic(strategy):
    """Bytes and messages per rank (headers included) of every strategy at every N
    of the traffic tables, and what the display rank receives in the gather."""
    for n in RANKS:
        rects, order = traffic_frame(n)
        plan, _ = plan_for(strategy, rects, order, (32, 512))
        sched = build(plan, Opaque(), model.Costs())
        want = _thread_counts(strategy, n)
        got = sched.counts()
        for r in range(n):
            before, after = want[r]
            for key in ("bytes_sent", "bytes_recv", "messages_sent", "messages_recv"):
                assert got[r][key] == before[key], (n, r, key)
        assert got[0]["gather_recv_bytes"] == want[0][1]["bytes_recv"] - want[0][0]["bytes_recv"], n
        total = counted(strategy, n)
        assert sum(c["messages_sent"] for c in got) == total["messages"]


def test_geometry_counts_samples_and_pixels():
    starts = np.array([[-1.0, 0.5, 0.5], [0.5, -1.0, 0.5], [0.5, 0.5, 0.5], [-1.0, 2.0, 0.5]])
    dirs = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    c = chords(starts, dirs, (0, 0, 0), (2, 1, 1))
    assert c == pytest.approx([2.0, 1.0, np.sqrt(2) / 2, 0.0])  # through, across, from inside, a miss
    g = FrameGeometry((64, 64, 64), 8, (256, 256))
    whole = FrameGeometry((64, 64, 64), 1, (256, 256))
    # the bricks take the samples of the whole (within the ray grid's sampling error)
    assert g.samples.sum() == pytest.approx(whole.samples.sum(), rel=0.08)
    assert 0 < g.active.max() <= 256 * 256
    assert g.covered((0, 8), (0, 0, 0, 0)) == (0, 0)


@needs_simgrid
def test_covered_pixels_of_a_composite_stay_inside_its_content():
    # a transfer function that leaves most of each brick empty: the measured
    # covered pixels, not the boxes' silhouette, bound the composite's
    g = FrameGeometry((64, 64, 64), 2, (256, 256))
    active = [0.3 * (r[2] - r[0]) * (r[3] - r[1]) for r in g.rects]
    g.measured(g.rects, active, g.samples)
    whole = (0, 0, 256, 256)
    n_all, _ = g.covered((0, 2), whole)
    _, hull, content = g._poly((0, 2))
    assert n_all <= min(hull, sum(active)) + 1
    assert n_all >= 0.9 * min(hull, sum(active))
    # one rank: its own covered pixels, whatever rectangle it is asked about
    r = g.rects[g.order[0]]
    assert abs(g.covered((0, 1), whole)[0] - g.active[g.order[0]]) <= 1
    assert abs(g.covered((0, 1), r)[0] - g.active[g.order[0]]) <= 1
    # a rectangle beside the content holds none of it
    beside = (content[2], 0, 256, 256) if content[2] < 256 else (0, content[3], 256, 256)
    assert g.covered((0, 2), beside)[0] == 0


def test_simgrid_actors_send_the_counted_messages():
    from diaphane.simulate.run import traffic
    names = list(STRATEGIES)
    for n in (5, 8):
        rows = traffic(n, names)
        for row in rows:
            want = _thread_counts(row["strategy"], n)
            for c in row["counts"]:
                before, after = want[c["rank"]]
                for key in ("bytes_sent", "bytes_recv", "messages_sent", "messages_recv"):
                    assert c[key] == before[key], (row["strategy"], n, c["rank"], key)
            root = next(c for c in row["counts"] if c["rank"] == 0)
            assert root["gather_recv_bytes"] == want[0][1]["bytes_recv"] - want[0][0]["bytes_recv"]


@needs_simgrid
def test_a_small_simulation_follows_the_platform(tmp_path):
    """Two ranks, serial compositing on a one-host platform: the composite time
    holds the message at the link's bandwidth; ten times the bandwidth saves
    what the closed form says; the renders share the host's two cores."""
    from diaphane.simulate.platforms import local
    from diaphane.simulate.run import in_process, sort_last_phase
    times, planned = [], []
    for bw in (1e9, 1e10):
        c = model.Costs(net_bandwidth=bw, net_latency=1e-5)
        plat = local(c, 2, str(tmp_path))
        geom = FrameGeometry((64, 64, 64), 2, (256, 256))
        phase = sort_last_phase(geom, "serial", c, "serial")
        res = in_process(_run_one, plat.path, list(plat.hosts), c, phase)
        times.append(res)
        planned.append(phase.schedule.plan_seconds)  # measured here: it varies with the machine's load
    slow, fast = times
    msg = sum(m.nbytes for st in phase.schedule.steps[1] for m in st.sends)
    assert msg > 0
    assert slow["composite"] >= msg / 1e9
    assert fast["composite"] < slow["composite"]
    saved = (slow["composite"] - planned[0]) - (fast["composite"] - planned[1])
    assert saved == pytest.approx(msg / 1e9 - msg / 1e10, rel=0.2)
    # both ranks render on the host's 2 cores at once: their work shares them
    assert max(phase.render) / 2 <= slow["render"] <= sum(phase.render) / 2 * 1.01


@needs_simgrid
def test_a_rank_on_a_slower_core_is_priced_with_its_own_kernels(tmp_path):
    """Each rank's own image-kernel costs (probed beside real frames): equal
    ones give the single-costs simulation exactly; a rank at 3× the blend,
    clear and copy costs has its own steps priced at 3× and the other rank's left as
    they were, and either way the frame composites more slowly."""
    from diaphane.simulate.compare import rank_costs
    from diaphane.simulate.platforms import local
    from diaphane.simulate.run import in_process, sort_last_phase
    c = model.Costs(net_bandwidth=1e10, net_latency=1e-5)
    plat = local(c, 2, str(tmp_path))
    geom = FrameGeometry((64, 64, 64), 2, (256, 256))
    slow = {"blend_pixel": 3 * c.blend_pixel, "blend_large_pixel": 3 * c.blend_large_pixel,
            "clear_pixel": 3 * c.clear_pixel, "place_pixel": 3 * c.place_pixel,
            "render_sample": 1.0}  # not an image kernel: left alone
    own = rank_costs(c, [slow, {}])
    assert own[0].render_sample == c.render_sample and own[0].blend_pixel == 3 * c.blend_pixel
    assert own[1] == c and rank_costs(c, None) is None
    phases = {}
    for name, rc in (("base", None), ("same", [c, c]), ("root", own), ("other", own[::-1])):
        phases[name] = sort_last_phase(geom, "serial", c, "serial", rank_costs=rc)
        phases[name].schedule.plan_seconds = 0.0  # timed as it is built: the same for all here
    sch = {k: ph.schedule for k, ph in phases.items()}
    own_steps = lambda s, r: [(st.before, st.prepare) for st in s.steps[r]]  # noqa: E731
    assert own_steps(sch["other"], 0) == own_steps(sch["base"], 0)
    assert sch["other"].gather_root_cost == sch["base"].gather_root_cost
    assert own_steps(sch["root"], 1) == own_steps(sch["base"], 1)
    assert sch["root"].steps[0][0].before == pytest.approx(3 * sch["base"].steps[0][0].before)
    assert sch["root"].gather_root_cost > sch["base"].gather_root_cost
    got = {k: in_process(_run_one, plat.path, list(plat.hosts), c, ph) for k, ph in phases.items()}
    total = lambda k: got[k]["composite"] + got[k]["gather"]  # noqa: E731
    assert total("same") == total("base")
    assert total("root") > total("base") and total("other") > total("base")
    # a message is decoded and blended with its receiver's own costs: a display rank
    # that decodes at 1 us per pixel pays exactly that on the one message it receives
    dec = sort_last_phase(geom, "serial", c, "serial",
                          rank_costs=rank_costs(c, [{"decode_pixel": 1e-6, "decode_sparse_pixel": 1e-6}, {}]))
    dec.schedule.plan_seconds = 0.0
    m = next(m for st in dec.schedule.steps[0] for m in st.recvs)
    slower = in_process(_run_one, plat.path, list(plat.hosts), c, dec)
    per = c.decode_sparse_pixel if m.sparse else c.decode_pixel
    assert slower["composite"] - got["base"]["composite"] == pytest.approx(m.npix * (1e-6 - per), rel=1e-6)
    with pytest.raises(SceneError, match="1 ranks' costs for a frame of 2 ranks"):
        sort_last_phase(geom, "serial", c, "serial", rank_costs=[c])


def test_every_rank_probes_its_image_kernels_beside_the_frames():
    """``bench --parallel sort-last --probe-kernels``: each row carries every
    rank's image kernels, positive, timed beside its frames."""
    from diaphane.bench import run_sort_last_bench
    from diaphane.simulate.calibrate import PIXEL_KERNELS

    def body(comm):
        return run_sort_last_bench(comm, "serial", ((64, 64),), 1, volume_size=32, probe=True)

    rows = run_threads(2, body)[0]
    assert len(rows) == 1 and len(rows[0]["kernels"]) == 2
    for k in rows[0]["kernels"]:
        assert set(k) == set(PIXEL_KERNELS) and all(v > 0 for v in k.values())
    # and as they ran inside the frames: the display rank placed and boxed, the other encoded
    root, other = rows[0]["kernels_in_frame"]
    assert set(root) | set(other) <= set(PIXEL_KERNELS) and all(v > 0 for v in [*root.values(), *other.values()])
    assert {"place_pixel", "bbox_pixel", "clear_pixel"} <= set(root), root
    assert {"encode_pixel", "encode_sparse_pixel"} & set(other) and "bbox_pixel" not in other, other
    r = subprocess.run([sys.executable, "-m", "diaphane", "bench", "--probe-kernels"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and "--probe-kernels" in r.stderr and "--parallel sort-last" in r.stderr
    r = subprocess.run([sys.executable, "-m", "diaphane", "bench", "--parallel", "sort-last", "--ranks", "2",
                        "--probe-kernels"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "under mpiexec" in r.stderr


@pytest.mark.skipif(mpi_missing() is not None, reason=mpi_missing() or "")
def test_the_real_runs_of_the_comparison_bind_ranks_when_asked():
    """``compare --bind`` (``compare.real(bind=True)``): each rank of the real
    ``mpiexec`` frames runs on one core of its own; without it, on every core
    this process may use.  The rows say where each rank ran."""
    from diaphane.simulate.compare import real
    mine = sorted(os.sched_getaffinity(0))
    for bind in (False, True):
        rows = real([2], [(32, 32)], ["serial"], reps=1, volume_size=16, bind=bind, timeout=300)
        assert len(rows) == 1 and rows[0]["ranks"] == 2 and rows[0]["composite_s"] > 0, rows
        cores = rows[0]["cores"]
        assert len(cores) == 2, cores
        if bind:
            assert all(len(c) == 1 for c in cores), cores
            if len(mine) >= 2:
                assert cores[0] != cores[1], f"both ranks bound to core {cores[0]}"
        else:
            assert cores == [mine, mine], (cores, mine)


def test_kernels_are_metered_per_thread_and_only_while_asked():
    from diaphane.composite.meter import active, metering, timed
    assert active() is None and timed("blend_pixel", 10, lambda x: x + 1, 1) == 2
    with metering() as m:
        timed("blend_pixel", 10, lambda: None)
        timed(lambda out: "encode_sparse_pixel" if out else "encode_pixel", 5, lambda: True)
        with metering() as inner:
            timed("clear_pixel", 4, lambda: None)
        assert active() is m and set(inner.pixels) == {"clear_pixel"}
        # another thread (a thread rank of the in-process communicator) has its own
        import threading
        seen = []
        t = threading.Thread(target=lambda: seen.append(active()))
        t.start()
        t.join()
        assert seen == [None]
    assert active() is None
    assert m.pixels == {"blend_pixel": 10, "encode_sparse_pixel": 5}
    assert set(m.rates()) == {"blend_pixel", "encode_sparse_pixel"} and m.rates(min_pixels=6).keys() == {"blend_pixel"}


def test_a_real_row_is_priced_in_frame_or_by_its_probe():
    from diaphane.simulate.compare import row_kernels
    probe = [{"blend_pixel": 1e-9, "blend_large_pixel": 2e-9, "place_pixel": 5e-10}, {"blend_pixel": 1e-9}]
    frame = [{"blend_pixel": 4e-9}, {}]
    row = {"kernels": probe, "kernels_in_frame": frame}
    assert row_kernels(row, "probe") == probe
    got = row_kernels(row)
    assert got[0] == {"blend_pixel": 4e-9, "blend_large_pixel": 4e-9, "place_pixel": 5e-10}
    assert got[1] == probe[1]
    assert row_kernels({"kernels": probe}) == probe and row_kernels({}) is None
    with pytest.raises(Exception, match="unknown pricing 'wall'"):
        row_kernels(row, "wall")


def _run_one(path, hosts, costs, phase):
    from diaphane.simulate.actors import Simulation
    return Simulation(path, hosts, costs, 2).run([phase])[0].stages


@needs_simgrid
def test_simulate_command(tmp_path):
    out, svg = str(tmp_path / "sim.json"), str(tmp_path / "sim.svg")
    r = subprocess.run([sys.executable, "-m", "diaphane", "simulate", "--ranks", "4,16", "--size", "256x256",
                        "--volume", "64", "--strategies", "radix-k,binary-swap,tree", "--json", out, "--plot", svg,
                        "--platform", "10gbe"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "best sort-last strategy" in r.stdout
    rows = json.load(open(out))["rows"]
    modes = {row["mode"] for row in rows}
    assert modes == {"sort-last", "sort-first", "groups"}
    assert all(row["frame_s"] > 0 for row in rows)
    assert {row["ranks"] for row in rows} == {4, 16}
    assert open(svg).read().startswith("<svg")
    r = subprocess.run([sys.executable, "-m", "diaphane", "simulate", "--platform", "nowhere"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "unknown platform 'nowhere'" in r.stderr


def test_calibration_files(tmp_path):
    c = model.Costs(render_sample=1e-8, source="test")
    p = model.save(c, str(tmp_path / "cal.json"), {"raw": 1})
    assert model.load(p) == c
    with open(p, "w") as fh:
        json.dump({"render_sample": -1}, fh)
    with pytest.raises(SceneError, match="render_sample must be a positive number"):
        model.load(p)
    with open(p, "w") as fh:
        json.dump({"speed": 1}, fh)
    with pytest.raises(SceneError, match="unknown calibration field"):
        model.load(p)
    with pytest.raises(SceneError, match="calibration file not found"):
        model.load(str(tmp_path / "none.json"))


def test_calibrate_measures_positive_costs(tmp_path):
    from diaphane.simulate.calibrate import measure_kernels
    k = measure_kernels(reps=1, size=128, volume_size=32)
    assert all(v > 0 for v in k.values())
    assert set(k) >= {"render_sample", "blend_pixel", "encode_pixel", "bbox_pixel", "bbox_covered_pixel"}
    assert os.path.basename(model.default_path()) == "calibration.json"

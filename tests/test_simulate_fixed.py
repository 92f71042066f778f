"""The simulator's fixed costs (per frame, per round, per message) and the
bounding box's two terms: each enters the simulated frame where the real code
pays it, and the calibration's arithmetic and measurement give them."""

from __future__ import annotations

import pytest

from diaphane.composite import STRATEGIES
from diaphane.simulate import model
from diaphane.simulate.actors import simgrid_reason
from diaphane.simulate.fixed import FLOOR, constants, measure
from diaphane.simulate.geometry import FrameGeometry, Opaque, traffic_frame
from diaphane.simulate.schedule import build, plan_for, recv_cost
from diaphane.transport.threads import run_threads

needs_simgrid = pytest.mark.skipif(simgrid_reason() is not None, reason=simgrid_reason() or "")


def _prepare(sched) -> list[float]:
    return [sum(st.prepare for st in steps) for steps in sched.steps]


@pytest.mark.parametrize("strategy", list(STRATEGIES))
def test_round_cost_is_paid_once_per_round_by_every_rank(strategy):
    n = 8
    rects, order = traffic_frame(n)
    plan, _ = plan_for(strategy, rects, order, (32, 512))
    base = _prepare(build(plan, Opaque(), model.Costs(round=1e-9)))
    more = _prepare(build(plan, Opaque(), model.Costs(round=1e-9 + 1e-3)))
    for r in range(n):
        assert more[r] - base[r] == pytest.approx(len(plan.rounds) * 1e-3)
    assert len(plan.rounds) >= 1


def test_bbox_costs_the_scan_and_the_covered_pixels():
    rects, order = traffic_frame(4)
    plan, _ = plan_for("radix-k", rects, order, (32, 512))
    a = build(plan, Opaque(), model.Costs(bbox_covered_pixel=1e-9)).gather_root_cost
    b = build(plan, Opaque(), model.Costs(bbox_covered_pixel=3e-9)).gather_root_cost
    assert b - a == pytest.approx(2e-9 * 32 * 512)  # opaque: every pixel of the final image is covered
    geom = FrameGeometry((64, 64, 64), 4, (256, 256))
    plan, _ = plan_for("radix-k", geom.rects, geom.order, geom.size)
    a = build(plan, geom, model.Costs(bbox_covered_pixel=1e-9)).gather_root_cost
    b = build(plan, geom, model.Costs(bbox_covered_pixel=3e-9)).gather_root_cost
    covered, _ = geom.covered((0, 4), (0, 0, 256, 256))
    assert 0 < covered < 256 * 256
    assert b - a == pytest.approx(2e-9 * covered)


def test_constants_from_the_tiny_timings():
    t = {"allgather": 30e-6, "idle0": 20e-6, "idle8": 36e-6, "exchange": 80e-6}
    c = constants(t, latency=5e-6, message_model=4e-6)
    assert c["round"] == pytest.approx(2e-6)
    assert c["message"] == pytest.approx((80e-6 - 20e-6 - 2e-6 - 10e-6) / 4)
    assert c["frame"] == pytest.approx(20e-6 + (30e-6 - 5e-6 - 4e-6))
    # the driver's tiny frames beyond the tight loop's exchange are paid once a frame
    d = constants(dict(t, driver=300e-6), latency=5e-6, message_model=4e-6)
    assert d["frame"] == pytest.approx(c["frame"] + 300e-6 - 80e-6)
    assert {k: v for k, v in d.items() if k != "frame"} == {k: v for k, v in c.items() if k != "frame"}
    assert constants(dict(t, driver=50e-6), 5e-6, 4e-6) == c  # no faster than the loop: nothing added
    # noise that makes a difference negative gives the floor, never a negative cost
    c = constants({"allgather": 1e-6, "idle0": 20e-6, "idle8": 10e-6, "exchange": 15e-6}, 5e-6, 4e-6)
    assert c == {"frame": 20e-6, "round": FLOOR, "message": FLOOR}
    model.Costs(**c)


def test_measure_times_the_real_code_on_two_ranks():
    got = run_threads(2, measure, 50)
    assert got[0] == got[1]  # every rank returns the same medians (the slowest rank's per repetition)
    t = got[0]
    assert set(t) == {"allgather", "idle0", "idle8", "exchange", "exchange_big", "driver"}
    assert t["exchange_big"] > t["exchange"]  # 256² dense pixels cost more than 8²
    assert t["driver"] > t["idle0"]  # the driver's frame does the exchange's work and more
    assert all(0 < v < 1.0 for v in t.values())
    mean = run_threads(2, measure, 50, "mean")[0]
    assert all(0 < v < 1.0 for v in mean.values())
    with pytest.raises(ValueError, match="stat must be one of median, mean, got 'max'"):
        measure(None, 50, "max")


@needs_simgrid
def test_frame_cost_is_on_every_frames_composite_time(tmp_path):
    from diaphane.simulate.platforms import local
    from diaphane.simulate.run import in_process, sort_last_phase
    times = []
    for frame in (1e-9, 2e-3):
        c = model.Costs(frame=frame, net_latency=1e-5)
        plat = local(c, 4, str(tmp_path))
        geom = FrameGeometry((64, 64, 64), 2, (128, 128))
        phase = sort_last_phase(geom, "direct-send", c, "direct-send")
        phase.schedule.plan_seconds = 0.0  # the plan's own measured time would differ between the two
        times.append(in_process(_composite, plat.path, list(plat.hosts), c, phase))
    assert times[1] - times[0] == pytest.approx(2e-3, rel=0.02)


def _composite(path, hosts, costs, phase):
    from diaphane.simulate.actors import Simulation
    return Simulation(path, hosts, costs, 4).run([phase])[0].stages["composite"]


@needs_simgrid
def test_effective_bandwidth_reproduces_the_real_exchange():
    """Timings whose dense exchange takes twice the simulated transfer time
    beyond the compute give half the bandwidth; a real exchange no slower than
    the compute alone gives none."""
    import dataclasses
    from diaphane.simulate.fixed import _exchange_extra, effective_bandwidth
    from diaphane.simulate.run import in_process
    c = model.Costs(net_bandwidth=2e9, net_latency=1e-5)
    free = in_process(_exchange_extra, dataclasses.replace(c, net_bandwidth=1e15), 2)
    paid = in_process(_exchange_extra, c, 2) - free
    assert paid > 0 and free > 0
    t = {"exchange": 1e-4, "exchange_big": 1e-4 + free + 2 * paid}
    assert effective_bandwidth(t, c, 2) == pytest.approx(1e9, rel=1e-3)
    assert effective_bandwidth({"exchange": 1e-4, "exchange_big": 1e-4 + free / 2}, c, 2) is None


def test_wall_clock_calibration_keeps_the_preemptions():
    """A median of short runs leaves out the rare long one (a preemption on a
    loaded machine); the mean of back-to-back runs, used with the wall clock,
    keeps it."""
    from diaphane.simulate.calibrate import _median
    now = [0.0]
    durations = iter([1.0] + [1.0, 1.0, 1.0, 13.0] * 2)  # warm-up, then 8 runs

    def fn():
        now[0] += next(durations)

    assert _median(fn, 8, lambda: now[0]) == 1.0
    now[0], durations = 0.0, iter([1.0] + [1.0, 1.0, 1.0, 13.0] * 2)
    assert _median(fn, 8, lambda: now[0], mean=True) == pytest.approx(4.0)


def test_blend_cost_per_pixel_follows_the_image_size():
    c = model.Costs(blend_pixel=2e-9, blend_large_pixel=6e-9)
    lo, hi = model.BLEND_SIZES
    assert c.blend(1000) == pytest.approx(1000 * 2e-9)
    assert c.blend(lo) == pytest.approx(lo * 2e-9)
    assert c.blend((lo + hi) / 2) == pytest.approx((lo + hi) / 2 * 4e-9)
    assert c.blend(4 * hi) == pytest.approx(4 * hi * 6e-9)
    assert c.blend(0) == 0.0
    # the schedule prices a round's full-frame blend at the large rate ...
    rects, order = traffic_frame(2, (1024, 1024))
    plan, _ = plan_for("serial", rects, order, (1024, 1024))
    flat = model.Costs(blend_pixel=2e-9, blend_large_pixel=2e-9)
    m = next(m for st in build(plan, Opaque(), c).steps[0] for m in st.recvs)
    assert m.npix == 1024 * 1024
    assert recv_cost(m, c) - recv_cost(m, flat) == pytest.approx(1024 * 1024 * 4e-9)
    # ... while the display rank blends nothing in the gather: its own piece is
    # copied into the frame (place_pixel per pixel), whatever the blend costs
    assert build(plan, Opaque(), c).gather_root_cost == build(plan, Opaque(), flat).gather_root_cost
    a = build(plan, Opaque(), model.Costs(place_pixel=1e-9)).gather_root_cost
    b = build(plan, Opaque(), model.Costs(place_pixel=3e-9)).gather_root_cost
    assert b - a == pytest.approx(1024 * 1024 * 2e-9)


def test_oversubscribed_wait_from_the_tiny_exchanges():
    from diaphane.simulate.fixed import oversubscribed_wait
    assert oversubscribed_wait({"exchange": 1e-4}, {"exchange": 1e-4 + 6e-3}) == pytest.approx(1e-3)
    assert oversubscribed_wait({"exchange": 1e-4}, {"exchange": 5e-5}) == FLOOR


@needs_simgrid
def test_oversubscribed_wait_only_where_ranks_outnumber_cores(tmp_path):
    """Serial compositing: the display rank receives N − 1 messages; with more
    ranks than the host's cores each costs ``oversubscribed_wait`` more."""
    from diaphane.simulate.platforms import local
    from diaphane.simulate.run import in_process, sort_last_phase
    got = {}
    for n in (2, 4):
        for wait in (1e-9, 1e-3):
            c = model.Costs(oversubscribed_wait=wait, net_latency=1e-5)
            plat = local(c, 2, str(tmp_path))
            geom = FrameGeometry((64, 64, 64), n, (128, 128))
            phase = sort_last_phase(geom, "serial", c, "serial")
            phase.schedule.plan_seconds = 0.0
            got[n, wait] = in_process(_polled, plat.path, list(plat.hosts), c, phase)
    assert got[2, 1e-3] == pytest.approx(got[2, 1e-9], abs=1e-6)  # 2 ranks, 2 cores: no wait
    assert got[4, 1e-3] - got[4, 1e-9] == pytest.approx(3e-3, rel=0.05)  # 3 messages to the display rank


def _polled(path, hosts, costs, phase):
    from diaphane.simulate.actors import Simulation
    return Simulation(path, hosts, costs, 2, polling=True).run([phase])[0].stages["composite"]

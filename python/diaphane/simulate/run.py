"""Running simulations: the phases of a table (every strategy and image size
for one platform and rank count) built from real plans, one SimGrid engine
per (platform, N) in a process of its own, and the rows they give."""

from __future__ import annotations

import multiprocessing as mp
import tempfile
import traceback
from typing import Any, Sequence

from ..composite import STRATEGIES
from ..errors import DiaphaneError, SceneError
from .actors import GroupsPhase, SortFirstPhase, SortLastPhase, Simulation
from .geometry import FrameGeometry, Opaque, traffic_frame
from .model import Costs
from .platforms import Platform
from .schedule import build, plan_for

#: strategies whose plan grows as N² (every rank against every strip): their
#: plan is built, and timed, only up to this many ranks
QUADRATIC = {"direct-send": 4096}


def strategies(names: str | Sequence[str] | None) -> list[str]:
    if names is None or names == "all":
        return list(STRATEGIES)
    out = [s.strip().lower() for s in (names.split(",") if isinstance(names, str) else names)]
    for s in out:
        if s not in STRATEGIES:
            raise SceneError(f"unknown compositing strategy {s!r}; choose from {', '.join(STRATEGIES)} or all")
    return out


def sort_last_phase(geom: Any, strategy: str, costs: Costs, name: str, options: dict | None = None,
                    rank_costs: Sequence[Costs] | None = None) -> SortLastPhase:
    """The sort-last frame of ``geom`` composited by ``strategy``.  ``rank_costs``:
    each rank's own constants (cores of unequal speed): every rank's steps are
    priced, and its actor's messages charged, with its own."""
    plan, secs = plan_for(strategy, geom.rects, geom.order, geom.size, **(options or {}))
    sched = build(plan, geom, costs, 0, secs)
    if rank_costs is not None:
        if len(rank_costs) != geom.n:
            raise SceneError(f"{len(rank_costs)} ranks' costs for a frame of {geom.n} ranks")
        own = [build(plan, geom, c, 0, secs) for c in rank_costs]
        sched.steps = [own[r].steps[r] for r in range(geom.n)]
        sched.final_cost = [own[r].final_cost[r] for r in range(geom.n)]
        sched.gather_root_cost = own[sched.root].gather_root_cost
    render = [float(geom.samples[r]) * (rank_costs or [costs] * geom.n)[r].render_sample for r in range(geom.n)]
    return SortLastPhase(sched, render, name, rank_costs=list(rank_costs) if rank_costs is not None else None)


def sort_first_phase(geom: FrameGeometry, workers: int, costs: Costs, name: str) -> SortFirstPhase:
    """Strips of equal work (the balancer's fixed point) over ``workers`` workers."""
    rows = geom.sample_rows()
    w, h = geom.size
    total = float(rows.sum())
    cum, edges, k = 0.0, [0], 1
    for y, s in enumerate(rows):
        cum += s
        while k < workers and cum >= total * k / workers:
            edges.append(y + 1)
            k += 1
    edges += [h] * (workers + 1 - len(edges))
    strips = []
    for a, b in zip(edges[:-1], edges[1:]):
        npix = (b - a) * w
        strips.append((float(rows[a:b].sum()) * costs.render_sample, npix, npix))
    return SortFirstPhase(strips, geom.size, name)


def phases_for(n: int, sizes, names, costs: Costs, volume, modes, groups) -> tuple[list, list[dict]]:
    """Every phase of a table for ``n`` ranks (the real plans, built and timed
    here), and what each row is."""
    import dataclasses
    phases, meta = [], []
    for size in sizes:
        geom = FrameGeometry(volume, n, size)
        if "sort-last" in modes:
            for s in names:
                if n > QUADRATIC.get(s, n):
                    continue
                phases.append(sort_last_phase(geom, s, costs, f"sort-last {s}"))
                meta.append({"mode": "sort-last", "strategy": s, "size": list(size),
                             "plan_s": phases[-1].schedule.plan_seconds,
                             "transfers": phases[-1].schedule.transfers})
        if "sort-first" in modes and n > 1:
            phases.append(sort_first_phase(geom, n - 1, costs, "sort-first"))
            meta.append({"mode": "sort-first", "strategy": "strips", "size": list(size)})
        if "groups" in modes:
            for L in groups:
                if L < 2 or n % L:
                    continue
                sub = FrameGeometry(volume, n // L, size)
                strat = "radix-k" if n // L > 2 else "direct-send"
                one = sort_last_phase(sub, strat, costs, "group")
                gphases = [dataclasses.replace(one, name=f"group {g}") for g in range(L)]
                phases.append(GroupsPhase(gphases, 3 * size[0] * size[1], f"groups L={L}"))
                meta.append({"mode": "groups", "strategy": f"L={L} {strat}", "size": list(size), "groups": L})
    return phases, meta


def run_phases(platform: Platform, n: int, phases: list, meta: list[dict], volume, costs: Costs) -> list[dict]:
    """One engine: ``phases`` on ``platform``; returns the rows."""
    results = Simulation(platform.path, list(platform.hosts), costs, platform.cores).run(phases)
    rows = []
    for m, res in zip(meta, results):
        st = res.stages
        row = dict(m, platform=platform.name, ranks=n, volume=list(volume), **{f"{k}_s": v for k, v in st.items()})
        if m["mode"] == "sort-last":
            row["composite_s"] = st.get("composite", 0.0) + st.get("gather", 0.0)
            row["exchange_s"] = st.get("composite", 0.0) - row["plan_s"]
            row["bytes"] = sum(c["bytes_sent"] for c in res.counts)
        elif m["mode"] == "groups":
            row["frame_interval_s"] = st.get("group_frame", 0.0) / m["groups"]
        rows.append(row)
    return rows


def _job(platforms: list[Platform], n: int, sizes, names, costs: Costs, volume, modes, groups) -> list[dict]:
    """Build the phases once; one engine (a process of its own) per platform."""
    phases, meta = phases_for(n, sizes, names, costs, volume, modes, groups)
    rows = []
    for plat in platforms:
        args = (plat, n, phases, meta, volume, costs)
        rows += in_process(run_phases, *args) if len(platforms) > 1 else run_phases(*args)
    return rows


def _child(conn, fn, args) -> None:
    try:
        conn.send(("ok", fn(*args)))
    except BaseException as exc:  # noqa: BLE001 - reported in the parent, with the cause
        conn.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
    finally:
        conn.close()


def in_process(fn, *args) -> Any:
    """``fn(*args)`` in a fresh process (a SimGrid engine is one per process)."""
    ctx = mp.get_context("spawn")
    a, b = ctx.Pipe(duplex=False)
    p = ctx.Process(target=_child, args=(b, fn, args))
    p.start()
    b.close()
    try:
        status, value = a.recv()
    except EOFError:
        p.join()
        raise DiaphaneError(f"the simulation process died (exit status {p.exitcode})") from None
    p.join()
    if status != "ok":
        raise DiaphaneError(f"simulation failed: {value.splitlines()[0]}\n{value}")
    return value


def simulate(platform: Platform | Sequence[Platform], ranks: Sequence[int], sizes: Sequence[tuple[int, int]],
             names: Sequence[str], costs: Costs, volume=(1024, 1024, 1024),
             modes=("sort-last", "sort-first", "groups"), groups=(4,), progress=None) -> list[dict]:
    """Rows of simulated frames, one process per rank count (its plans built once,
    one SimGrid engine per platform)."""
    plats = [platform] if isinstance(platform, Platform) else list(platform)
    rows: list[dict] = []
    for n in ranks:
        for plat in plats:
            if n > len(plat.hosts):
                raise SceneError(f"{n} ranks need {n} hosts; platform {plat.name} has {len(plat.hosts)}")
        got = in_process(_job, plats, int(n), [tuple(s) for s in sizes], list(names), costs,
                         tuple(int(v) for v in volume), tuple(modes), tuple(groups))
        rows += got
        if progress is not None:
            progress(n, got)
    return rows


def best(rows: list[dict], key: str = "composite_s") -> dict:
    """Per (platform, size, N): the sort-last strategy with the least ``key``."""
    out: dict[tuple, dict] = {}
    for r in rows:
        if r["mode"] != "sort-last":
            continue
        k = (r["platform"], tuple(r["size"]), r["ranks"])
        if k not in out or r[key] < out[k][key]:
            out[k] = r
    return out


def crossovers(rows: list[dict], a: str, b: str, key: str = "composite_s") -> list[tuple]:
    """Where strategy ``b`` starts beating ``a`` (or the reverse) as N grows:
    (platform, size, N before, N after, winner after)."""
    table: dict[tuple, dict[int, dict[str, float]]] = {}
    for r in rows:
        if r["mode"] == "sort-last" and r["strategy"] in (a, b):
            table.setdefault((r["platform"], tuple(r["size"])), {}).setdefault(r["ranks"], {})[r["strategy"]] = r[key]
    out = []
    for (plat, size), by_n in sorted(table.items()):
        ns = [n for n in sorted(by_n) if a in by_n[n] and b in by_n[n]]
        for n0, n1 in zip(ns, ns[1:]):
            w0 = a if by_n[n0][a] <= by_n[n0][b] else b
            w1 = a if by_n[n1][a] <= by_n[n1][b] else b
            if w0 != w1:
                out.append((plat, size, n0, n1, w1))
    return out


# -- the traffic tables, simulated -------------------------------------------------------

def _traffic_job(platform: Platform, n: int, size, names, costs: Costs) -> list[dict]:
    rects, order = traffic_frame(n, size)
    phases = []
    for s in names:
        plan, secs = plan_for(s, rects, order, tuple(size))
        phases.append(SortLastPhase(build(plan, Opaque(), costs, 0, secs), [0.0] * n, s))
    results = Simulation(platform.path, list(platform.hosts), costs, platform.cores).run(phases)
    return [{"strategy": s, "ranks": n, "counts": sorted(res.counts, key=lambda c: c["rank"])}
            for s, res in zip(names, results)]


def traffic(n: int, names: Sequence[str], costs: Costs | None = None, size=(32, 512)) -> list[dict]:
    """Per-rank bytes and messages of the traffic tables' frames, counted by the
    SimGrid actors (on the local platform)."""
    from .platforms import local
    costs = costs or Costs()
    with tempfile.TemporaryDirectory() as tmp:
        plat = local(costs, 2, tmp)
        return in_process(_traffic_job, plat, int(n), tuple(size), list(names), costs)

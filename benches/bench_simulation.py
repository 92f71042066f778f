"""The simulator against real runs here, then at scale (docs/simulation.md).

    .venv/bin/python benches/bench_simulation.py compare --ranks 2,3,4 --sizes 512,1024 --reps 5 --rounds 2
    .venv/bin/python benches/bench_simulation.py scale --ranks 64,256,1024,4096 --sizes 1024,4096
    .venv/bin/python benches/bench_simulation.py merge A/scale.json B/scale.json --out C
    .venv/bin/python benches/bench_simulation.py plans --ranks 64,256,1024,4096

``compare``: measure the cost constants (``diaphane bench --calibrate``: the
kernels, here in wall-clock seconds so that they see the load the real runs
beside them see, MPI's latency and bandwidth between two ranks, and the fixed
costs per frame, round and message of the real code on tiny images), run
``mpiexec -n N diaphane bench --parallel sort-last`` for each N, and simulate
the same frames (the ranks' real rectangles, covered pixels and samples) on
this machine's platform with the mean of the calibrations just before and
just after the real runs.  The image kernels (blend, clear, encode, decode,
bounding box) are further priced per rank and per row with each rank's own
kernels probed beside that row's frames, all ranks at once
(``--probe-kernels``; ``--no-probe`` leaves the calibrations' alone): on a
virtual machine the memory bandwidth of each core moves with its neighbours
within minutes and differs between the cores of one job.  Calibration and
real runs alternate ``--rounds`` times; the table gives the median over rounds
of the real composite time and of the simulated one.

``scale``: every strategy on both cluster platforms for the given rank counts
and image sizes (one SimGrid engine per platform and N), written as JSON, a
markdown table and an SVG plot.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "python"))


def compare(args) -> int:
    from diaphane.simulate import compare as cmp
    from diaphane.simulate.calibrate import calibrate
    from dataclasses import fields
    from diaphane.simulate.model import Costs, save
    ns = [int(n) for n in args.ranks.split(",")]
    sizes = [(int(s), int(s)) for s in args.sizes.split(",")]
    names = args.strategies.split(",")
    rounds, loads = [], []
    for k in range(args.rounds):
        # the kernels and the fixed costs timed in wall seconds just before and just after
        # the real runs (the mean of both): under the load the real runs see
        load0 = os.getloadavg()[0]
        before, m0 = calibrate(args.reps, clock="wall")
        real = cmp.real(ns, sizes, names, args.reps, args.volume_size, probe=args.probe, bind=args.bind)
        after, m1 = calibrate(args.reps, clock="wall")
        costs = Costs(**{f.name: (getattr(before, f.name) + getattr(after, f.name)) / 2
                         for f in fields(Costs) if f.name != "source"}, source=before.source)
        save(costs, os.path.join(args.out, f"calibration-{k}.json"), {"before": m0, "after": m1})
        sim = cmp.simulated(costs, ns, sizes, names, args.volume_size, real_rows=real if args.probe else None,
                            pricing=args.pricing)
        rows = cmp.join(real, sim)
        rounds.append(rows)
        loads.append((load0, os.getloadavg()[0]))
        print(f"round {k} (load average {load0:.1f} before, {loads[-1][1]:.1f} after):\n{cmp.markdown(rows)}\n",
              flush=True)
    merged = []
    for i, r in enumerate(rounds[0]):
        real_s = statistics.median(rr[i]["real_s"] for rr in rounds)
        sim_s = statistics.median(rr[i]["sim_s"] for rr in rounds)
        merged.append(dict(r, real_s=real_s, sim_s=sim_s, ratio=sim_s / real_s))
    text = cmp.markdown(merged)
    worst = max(abs(r["ratio"] - 1) for r in merged)
    print(f"median over {args.rounds} rounds:\n{text}\nlargest deviation {worst * 100:.0f} %")
    for w in sorted({r["width"] for r in merged}):
        at = [r["ratio"] for r in merged if r["width"] == w]
        print(f"{w}²: {sum(abs(x - 1) <= 0.25 for x in at)} of {len(at)} within 25 %, "
              f"median ratio {statistics.median(at):.2f}")
    print(f"all: {sum(abs(r['ratio'] - 1) <= 0.25 for r in merged)} of {len(merged)} within 25 %, "
          f"median ratio {statistics.median(r['ratio'] for r in merged):.2f}; load averages {loads}")
    with open(os.path.join(args.out, "compare.json"), "w") as fh:
        json.dump({"rounds": rounds, "median": merged, "load_average": loads, "pricing": args.pricing,
                   "bind": args.bind}, fh, indent=2)
    with open(os.path.join(args.out, "compare.md"), "w") as fh:
        fh.write(text + "\n")
    return 0


def scale(args) -> int:
    from diaphane.simulate import model
    from diaphane.simulate.platforms import platform
    from diaphane.simulate.run import simulate, strategies
    costs = model.load(args.calibration)
    ns = [int(n) for n in args.ranks.split(",")]
    sizes = [(int(s), int(s)) for s in args.sizes.split(",")]
    rows = []
    plats = [platform(name) for name in args.platforms.split(",")]
    for n in ns:  # the plans of each N built once, simulated on every platform
        got = simulate(plats, [n], sizes, strategies(args.strategies), costs, (args.volume,) * 3,
                       tuple(args.modes.split(",")), (4,))
        rows += got
        print(f"N={n}: {len(got)} rows", flush=True)
        with open(os.path.join(args.out, "scale.json"), "w") as fh:
            json.dump({"costs": costs.to_dict(), "rows": rows}, fh, indent=2)
    report(rows, strategies(args.strategies), args.out)
    return 0


def report(rows: list[dict], names: list[str], out: str) -> str:
    """The markdown table, crossovers and plot of simulated rows."""
    from diaphane.cli.simulate import plot
    from diaphane.simulate.run import best, crossovers
    lines = ["| platform | image | N | " + " | ".join(names) + " | best | sort-first | groups L=4 (interval) |",
             "|" + "---|" * (len(names) + 6)]
    keyed: dict = {}
    for r in rows:
        keyed.setdefault((r["platform"], tuple(r["size"]), r["ranks"]), []).append(r)
    bests = best(rows)
    for (p, size, n), rs in sorted(keyed.items()):
        sl = {r["strategy"]: r for r in rs if r["mode"] == "sort-last"}
        cells = ["–" if sl.get(s) is None else f"{sl[s]['composite_s'] * 1e3:.1f} ({sl[s]['exchange_s'] * 1e3:.1f})"
                 for s in names]
        sf = next((r for r in rs if r["mode"] == "sort-first"), None)
        gr = next((r for r in rs if r["mode"] == "groups"), None)
        lines.append(f"| {p} | {size[0]}² | {n} | " + " | ".join(cells) + f" | {bests[(p, size, n)]['strategy']} | "
                     + (f"{sf['frame_s'] * 1e3:.1f}" if sf else "–") + " | "
                     + (f"{gr['frame_interval_s'] * 1e3:.1f}" if gr else "–") + " |")
    cross = [f"- {a} / {b}, {p}, {size[0]}²: between N = {n0} and {n1}, {w} is faster above"
             for a, b in (("binary-swap", "radix-k"), ("tree", "radix-k"), ("direct-send", "radix-k"))
             for p, size, n0, n1, w in crossovers(rows, a, b)]
    cross_x = [f"- exchange only, {a} / {b}, {p}, {size[0]}²: between N = {n0} and {n1}, {w} is faster above"
               for a, b in (("binary-swap", "radix-k"), ("tree", "radix-k"))
               for p, size, n0, n1, w in crossovers(rows, a, b, "exchange_s")]
    text = "\n".join(lines) + "\n\n" + "\n".join(cross + cross_x) + "\n"
    print(text)
    with open(os.path.join(out, "scale.md"), "w") as fh:
        fh.write(text)
    with open(os.path.join(out, "scale.svg"), "w") as fh:
        fh.write(plot(rows))
    return text


def merge(args) -> int:
    """One table from several ``scale`` runs' JSON files."""
    from diaphane.simulate.run import strategies
    rows = []
    for path in args.files:
        with open(path) as fh:
            rows += json.load(fh)["rows"]
    report(rows, strategies(args.strategies), args.out)
    return 0


def plans(args) -> int:
    """The CPU time of one frame's plan: every rank's (what the simulator walks)
    against one rank's own part (what each rank builds per frame), per strategy
    and N, on the scale runs' frame (a dense volume, the default camera)."""
    import time
    from diaphane.composite import STRATEGIES
    from diaphane.simulate.geometry import FrameGeometry

    def cpu(fn) -> float:
        best = float("inf")
        for _ in range(args.reps):
            t0 = time.thread_time()
            fn()
            best = min(best, time.thread_time() - t0)
        return best

    def build(name, geom, rank):
        plan = STRATEGIES[name].plan(geom.rects, geom.order, geom.size, rank=rank)
        for rnd in plan.rounds:
            rnd.sends(0 if rank is None else rank)

    names = [n.strip() for n in args.strategies.split(",")]
    rows = []
    print("| N | strategy | every rank's plan ms | rank 0's own ms | rank N/2's own ms |\n|---|---|---|---|---|")
    for n in (int(v) for v in args.ranks.split(",")):
        geom = FrameGeometry((args.volume,) * 3, n, (args.size, args.size))
        for name in names:
            whole = cpu(lambda: build(name, geom, None)) if n <= args.whole_up_to else float("nan")
            own = [cpu(lambda: build(name, geom, r)) for r in (0, n // 2)]
            rows.append({"ranks": n, "strategy": name, "whole_s": whole, "own_s": own})
            print(f"| {n} | {name} | {whole * 1e3:.1f} | {own[0] * 1e3:.2f} | {own[1] * 1e3:.2f} |", flush=True)
    with open(os.path.join(args.out, "plans.json"), "w") as fh:
        json.dump(rows, fh, indent=2)
    return 0


def main() -> int:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="what", required=True)
    c = sub.add_parser("compare")
    c.add_argument("--ranks", default="2,3,4")
    c.add_argument("--sizes", default="512,1024")
    c.add_argument("--strategies", default="serial,direct-send,binary-swap,radix-k,tree")
    c.add_argument("--reps", type=int, default=5)
    c.add_argument("--rounds", type=int, default=2)
    c.add_argument("--volume-size", type=int, default=256)
    c.add_argument("--no-probe", dest="probe", action="store_false",
                   help="price the image kernels with the calibrations around the runs alone, not with each "
                        "rank's kernels probed beside its frames")
    c.add_argument("--pricing", choices=("in-frame", "probe"), default="in-frame",
                   help="price each rank's image kernels at what they took inside its real frames (in-frame, "
                        "the default) or at what they took when probed alone beside them (probe)")
    c.add_argument("--bind", action="store_true",
                   help="hold each rank on one core (mpiexec -bind-to core): this VM's two cores stream memory "
                        "at different speeds, and a rank that moves between them composites at neither's probe")
    s = sub.add_parser("scale")
    s.add_argument("--ranks", default="64,256,1024,4096")
    s.add_argument("--sizes", default="1024,4096")
    s.add_argument("--platforms", default="10gbe,infiniband")
    s.add_argument("--strategies", default="all")
    s.add_argument("--modes", default="sort-last,sort-first,groups")
    s.add_argument("--volume", type=int, default=1024)
    s.add_argument("--calibration", default=None)
    pl = sub.add_parser("plans")
    pl.add_argument("--ranks", default="64,256,1024,4096")
    pl.add_argument("--strategies", default="serial,direct-send,binary-swap,radix-k,tree")
    pl.add_argument("--size", type=int, default=1024)
    pl.add_argument("--volume", type=int, default=1024)
    pl.add_argument("--reps", type=int, default=3)
    pl.add_argument("--whole-up-to", type=int, default=1024, help="every rank's plan only up to this N (direct send's is N²)")
    m = sub.add_parser("merge")
    m.add_argument("files", nargs="+")
    m.add_argument("--strategies", default="all")
    for p in (c, s, pl, m):
        p.add_argument("--out", default=os.path.join(ROOT, "bench-results", "simulation"))
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    return {"compare": compare, "scale": scale, "plans": plans, "merge": merge}[args.what](args)


if __name__ == "__main__":
    sys.exit(main())

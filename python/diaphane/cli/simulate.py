"""``diaphane simulate``: frames of every strategy at rank counts beyond this
machine, simulated on a cluster platform (SimGrid) with the real plans."""

from __future__ import annotations

import argparse
import math

from .options import _size, write_json, write_text


def _ranks(text: str) -> list[int]:
    try:
        vals = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"ranks must be comma-separated integers, got {text!r}")
    if not vals or min(vals) < 1:
        raise argparse.ArgumentTypeError(f"ranks must be positive integers, got {text!r}")
    return vals


def _volume(text: str) -> tuple[int, int, int]:
    try:
        vals = tuple(int(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) == 1:
        vals = vals * 3
    if len(vals) != 3 or min(vals) < 2:
        raise argparse.ArgumentTypeError(f"volume must be N or X,Y,Z voxels (at least 2), got {text!r}")
    return vals  # type: ignore[return-value]


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..simulate.platforms import DEFAULT, PLATFORMS
    p.add_argument("--ranks", type=_ranks, default=[64, 256, 1024, 4096], help="rank counts (default 64,256,1024,4096)")
    p.add_argument("--size", type=lambda s: [_size(x) for x in s.split(",")], default=[(2048, 2048)],
                   help="image sizes, e.g. 1024x1024,4096x4096 (default 2048x2048)")
    p.add_argument("--platform", default=None, metavar="NAME|FILE",
                   help=f"{', '.join(PLATFORMS)} (default {DEFAULT}) or a SimGrid platform file")
    p.add_argument("--strategies", default="all", help="comma-separated compositing strategies, or all")
    p.add_argument("--modes", default="sort-last,sort-first,groups", help="frame structures to simulate")
    p.add_argument("--groups", type=_ranks, default=[4], help="processor groups L for the groups mode (default 4)")
    p.add_argument("--volume", type=_volume, default=(1024, 1024, 1024), metavar="X,Y,Z",
                   help="voxels of the (dense) volume (default 1024^3)")
    p.add_argument("--calibration", default=None, metavar="FILE",
                   help="costs measured by `diaphane bench --calibrate` (default: the last one written)")
    p.add_argument("--plot", metavar="FILE.svg", help="composite and frame time against N, per strategy")
    p.add_argument("--json", metavar="FILE", help="write the rows as JSON")


def _row_text(r: dict) -> str:
    ms = lambda k: f"{r[k] * 1e3:10.2f}" if k in r else f"{'':>10}"  # noqa: E731
    return (f"{r['platform']:<11} {r['size'][0]}x{r['size'][1]:<6} {r['ranks']:>5} {r['mode']:<10} "
            f"{r['strategy']:<14} {ms('composite_s')} {ms('plan_s')} {ms('frame_s')}")


def plot(rows: list[dict]) -> str:
    from ..telemetry.plots import curves_svg, stack_svg
    charts = []
    keys = sorted({(r["platform"], tuple(r["size"])) for r in rows})
    for plat, size in keys:
        for key, label in (("composite_s", "composite"), ("frame_s", "frame")):
            series: dict[str, list] = {}
            for r in rows:
                if r["platform"] == plat and tuple(r["size"]) == size and r.get(key, 0) > 0:
                    name = r["strategy"] if r["mode"] == "sort-last" else f"{r['mode']} {r['strategy']}"
                    series.setdefault(name, []).append((math.log2(r["ranks"]), math.log10(r[key] * 1e3)))
            if series:
                charts.append(curves_svg(series, "log2 N (ranks)", f"log10 {label} ms",
                                         f"{plat}, {size[0]}x{size[1]}: {label} time"))
    return stack_svg(charts)


def cmd_simulate(args: argparse.Namespace) -> int:
    from ..simulate import model
    from ..simulate.actors import load_simgrid
    from ..simulate.platforms import platform
    from ..simulate.run import best, crossovers, simulate, strategies
    load_simgrid()  # a clear error now if SimGrid is missing
    costs = model.load(args.calibration)
    plat = platform(args.platform)
    names = strategies(args.strategies)
    modes = tuple(m.strip() for m in args.modes.split(",") if m.strip())
    for m in modes:
        if m not in ("sort-last", "sort-first", "groups"):
            from ..errors import SceneError
            raise SceneError(f"unknown mode {m!r} (sort-last, sort-first, groups)")
    print(f"platform {plat.name}: {plat.description}")
    print(f"costs: {costs.source}")
    print(f"{'platform':<11} {'size':<11} {'N':>5} {'mode':<10} {'strategy':<14} {'composite ms':>10} "
          f"{'(plan ms)':>10} {'frame ms':>10}")

    def show(n, got):
        for r in got:
            print(_row_text(r), flush=True)

    rows = simulate(plat, args.ranks, args.size, names, costs, args.volume, modes, args.groups, progress=show)
    print("\nbest sort-last strategy (composite time):")
    for (p, size, n), r in sorted(best(rows).items()):
        print(f"  {size[0]}x{size[1]} N={n:<5} {r['strategy']:<12} {r['composite_s'] * 1e3:.2f} ms")
    for a, b in (("binary-swap", "radix-k"), ("tree", "radix-k"), ("direct-send", "radix-k")):
        for p, size, n0, n1, w in crossovers(rows, a, b):
            print(f"  crossover {a} / {b} at {size[0]}x{size[1]}: between N={n0} and N={n1}, {w} wins above")
    if args.json:
        write_json(args.json, {"kind": "simulation", "platform": plat.name, "costs": costs.to_dict(), "rows": rows})
    if args.plot:
        write_text(args.plot, plot(rows))
    return 0

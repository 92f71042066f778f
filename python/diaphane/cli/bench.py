"""``diaphane bench``: the standard scenes, and the parallel modes' benchmarks."""

from __future__ import annotations

import argparse

from .options import write_json, write_text


def _report(args: argparse.Namespace, rows, kind: str, table, plot) -> int:
    """Print a bench's table on the display rank (``rows`` is None on the others) and
    write its --json rows and its --plot."""
    if rows is None:
        return 0
    table(rows)
    if args.json:
        write_json(args.json, {"kind": kind, "rows": rows})
    if args.plot:
        write_text(args.plot, plot(rows))
    return 0


def _bench_balance(comm, args: argparse.Namespace) -> int:
    from ..bench import balance_plot, print_balance_table, run_balance_bench
    balances = (args.balance,) if args.balance else ("static", "dynamic")
    rows = run_balance_bench(comm, args.camera_path, balances, args.balance_cost, args.sizes[0], args.volume_size,
                             args.threads, args.telemetry_writer)
    return _report(args, rows, "balance", print_balance_table, balance_plot)


def _bench_sort_last(comm, args: argparse.Namespace) -> int:
    from ..bench import print_sort_last_table, run_sort_last_bench
    rows = run_sort_last_bench(comm, args.strategies, args.sizes, args.reps, args.volume_size, args.threads,
                               args.telemetry_writer, probe=args.probe_kernels)
    if rows is None:
        return 0
    print_sort_last_table(rows)
    if args.json:
        write_json(args.json, {"kind": "sort-last", "rows": rows})
    if args.plot:
        from ..telemetry import gantt_svg
        from ..composite import choose
        largest = max(r["width"] * r["height"] for r in rows)
        at_largest = [r for r in rows if r["width"] * r["height"] == largest]
        pick = choose(at_largest[0]["ranks"], largest)
        big = next((r for r in at_largest if r["strategy"] == pick), at_largest[0])
        size = (big["width"], big["height"])
        table = [["strategy", "N", "size", "frame ms", "composite ms"]] + [
            [r["strategy"], str(r["ranks"]), f"{r['width']}x{r['height']}", f"{r['frame_s'] * 1e3:.1f}",
             f"{r['composite_s'] * 1e3:.1f}"] for r in rows]
        write_text(args.plot, gantt_svg(big["records"], f"sort-last {big['strategy']}, {big['ranks']} ranks, "
                                         f"{size[0]}x{size[1]}: one frame per rank", table))
    return 0


def _bench_sort_first(comm, args: argparse.Namespace, latency: float = 0.0) -> list | None:
    from ..bench import run_sort_first_bench
    slow = None
    if args.slow:
        r, f = args.slow.split(":")
        slow = {int(r): float(f)}
    return run_sort_first_bench(comm, args.schemes, args.sizes[0], args.frames, args.volume_size, args.mode,
                                slow, args.threads, telemetry=args.telemetry_writer)


def _bench_sort_first_local(args: argparse.Namespace) -> int:
    """The sort-first curves: every rank count of --ranks as in-process ranks."""
    from ..transport import run_threads
    rows = []
    for n in [int(x) for x in args.ranks.split(",")]:
        if n == 1:
            from ..transport import SelfComm
            rows += _bench_sort_first(SelfComm(), args) or []
        else:
            rows += run_threads(n, _bench_sort_first, args, latency=args.latency)[0] or []
    _finish_sort_first(args, rows)
    return 0


def _finish_sort_first(args: argparse.Namespace, rows: list) -> None:
    from ..bench import print_sort_first_table, sort_first_curves
    print_sort_first_table(rows)
    if args.json:
        write_json(args.json, {"kind": "sort-first", "rows": rows})
    if args.plot:
        write_text(args.plot, sort_first_curves(rows))


def _bench_series(comm, args: argparse.Namespace) -> int:
    from ..bench import print_series_table, run_series_bench, series_curves
    rows = run_series_bench(comm, args.frames, args.volume_size, args.sizes[0],
                            args.parallel if args.parallel else "sort-last", None, args.threads,
                            args.telemetry_writer)
    return _report(args, rows, "series", print_series_table, series_curves)


def _bench_transport(args: argparse.Namespace) -> int:
    from .. import bench_transport as bt
    from ..transport import world
    comm = world()
    if comm.size > 1:  # under mpiexec: the compositing part, on these ranks
        from .. import datasets
        from ..io import open_volume
        vol = open_volume(args.input) if args.input else datasets.demo("ct-phantom", 96 if args.quick else 160)
        res = {"machine": bt.machine(), "quick": args.quick, "composite": bt.composite_rows(
            vol, (256, 256) if args.quick else (512, 512), 4 if args.quick else 10), "codecs": []}
        if comm.rank != 0:
            return 0
    else:
        res = bt.run(args.input, quick=args.quick)
    print(bt.markdown(res), end="")
    if args.json:
        write_json(args.json, dict(res, kind="transport"))
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    """Every bench writes the frames' telemetry when --telemetry is given (one
    writer, on the display rank of the run, shared by the in-process ranks)."""
    from ..transport import world
    args.telemetry_writer = None
    if args.telemetry and world().rank == 0:
        from ..telemetry import JsonlWriter
        args.telemetry_writer = JsonlWriter(args.telemetry)
    try:
        return _bench(args)
    finally:
        if args.telemetry_writer is not None:
            args.telemetry_writer.close()


def _bench(args: argparse.Namespace) -> int:
    if args.transport:
        return _bench_transport(args)
    if args.calibrate:
        from ..simulate.calibrate import calibrate, describe
        from ..simulate.model import save
        costs, measured = calibrate(args.reps)
        print(describe(costs, measured))
        print(f"wrote {save(costs, args.json, measured)}")
        return 0
    if args.mesh:
        from ..mesh import open_mesh
        from ..mesh.bench import print_mesh_bench, run_mesh_bench
        rows = run_mesh_bench(open_mesh(args.mesh, field=args.field), args.threads or [1], args.sizes[0], args.reps,
                              args.method)
        print_mesh_bench(rows)
        if args.json:
            write_json(args.json, {"kind": "mesh", "mesh": args.mesh, "rows": rows})
        return 0
    if args.threads is not None and len(args.threads) > 1:
        from ..errors import SceneError
        raise SceneError("a list of --threads is for --mesh; give one number")
    args.threads = args.threads[0] if args.threads else None
    if args.series:
        from ..transport import guarded, run_threads, world
        comm = world()
        ranks = int(args.ranks.split(",")[0])
        if comm.size == 1 and ranks > 1:
            run_threads(ranks, _bench_series, args)
            return 0
        return guarded(comm, _bench_series, comm, args)
    if args.profile:
        from ..bench import print_profile, run_profile
        rows = run_profile(args.sizes, args.threads, args.volume_size, args.reps)
        print_profile(rows)
        if args.json:
            write_json(args.json, {"kind": "profile", "rows": rows})
        return 0
    if args.parallel == "sort-first":
        from ..transport import guarded, run_threads, world
        comm = world()
        if comm.size == 1:
            return _bench_sort_first_local(args)
        rows = guarded(comm, _bench_sort_first, comm, args)
        if comm.rank == 0:
            _finish_sort_first(args, rows)
        return 0
    if args.camera_path and args.parallel != "sort-last":
        from ..errors import SceneError
        raise SceneError("--camera-path is for the sort-last balancing experiments: add --parallel sort-last")
    if args.probe_kernels and (args.parallel != "sort-last" or args.camera_path):
        from ..errors import SceneError
        raise SceneError("--probe-kernels times the kernels beside the sort-last benchmark's frames: "
                         "add --parallel sort-last (without --camera-path)")
    if args.parallel == "sort-last":
        from ..transport import guarded, run_threads, world
        comm = world()
        ranks = int(args.ranks.split(",")[0])
        body = _bench_balance if args.camera_path else _bench_sort_last
        if args.camera_path:
            from ..model.paths import PATHS
            if args.camera_path not in PATHS:
                from ..errors import SceneError
                raise SceneError(f"unknown camera path {args.camera_path!r}; choose one of {', '.join(PATHS)}")
        if comm.size == 1 and ranks > 1:
            if args.probe_kernels:
                from ..errors import SceneError
                raise SceneError("--probe-kernels times each rank's process: run the ranks under mpiexec, "
                                 "not in one process (--ranks)")
            run_threads(ranks, body, args)
            return 0
        return guarded(comm, body, comm, args)
    from ..bench import run_bench, print_table
    records = run_bench(sizes=args.sizes, reps=args.reps, threads=args.threads, scenes=args.scenes,
                        volume_size=args.volume_size, telemetry=args.telemetry_writer)
    print_table(records)
    if args.json:
        write_json(args.json, {"records": records})
    return 0

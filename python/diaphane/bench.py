"""Standard benchmark scenes for ``diaphane bench``.

Frame times are medians over repeated renders after one warm-up render (which
also builds the macrocell grid); samples per second count interpolated samples,
not skipped space.  Compare ratios measured in the same run, not absolute
times: machines are shared and noisy.
"""

from __future__ import annotations

import math
import os
import statistics
import time
from typing import Any, Callable

from . import datasets
from .model.camera import Camera
from .model.transfer import TransferFunction


def ml_bands_tf() -> TransferFunction:
    """Opacity only in narrow bands of Marschner–Lobb's [0, 1] range (the VTK comparison's TF)."""
    return TransferFunction(
        colors=[(0.0, 0.23, 0.30, 0.75), (0.5, 0.87, 0.87, 0.87), (1.0, 0.71, 0.02, 0.15)],
        opacities=[(0.0, 0.0), (0.22, 0.0), (0.25, 0.6), (0.28, 0.0), (0.48, 0.0), (0.5, 0.7),
                   (0.52, 0.0), (0.72, 0.0), (0.75, 0.8), (0.78, 0.0), (1.0, 0.0)],
        domain=(0.0, 1.0))


def ml_camera(distance: float = 7.0, elevation: float = 30.0, fov: float = 30.0) -> Camera:
    """Perspective, ``fov``° view angle, ``distance`` from the centre of [-1, 1]³, ``elevation``° up."""
    el = math.radians(elevation)
    return Camera((0.0, -distance * math.cos(el), distance * math.sin(el)), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0),
                  fov=fov)


def _scenes(volume_size: int) -> dict[str, Callable[[], tuple]]:
    cache: dict[str, Any] = {}

    def ml():
        if "ml" not in cache:
            cache["ml"] = datasets.marschner_lobb(volume_size)
        return cache["ml"]

    def ct():
        if "ct" not in cache:
            cache["ct"] = datasets.ct_phantom(volume_size)
        return cache["ct"]

    def ct_tf(v):
        return TransferFunction.preset("bone", v.value_range, "high", 0.4)

    return {
        "ml-composite": lambda: (ml(), ml_camera(), ml_bands_tf(), dict(method="composite")),
        "ml-composite-exact": lambda: (ml(), ml_camera(), ml_bands_tf(),
                                       dict(method="composite", early_termination=None)),
        "ml-shaded": lambda: (ml(), ml_camera(), ml_bands_tf(), dict(method="composite", shading=True)),
        "ml-mip": lambda: (ml(), ml_camera(), ml_bands_tf(), dict(method="mip")),
        "ct-shaded": lambda: (ct(), Camera.fit(ct(), 30, 20), ct_tf(ct()), dict(method="composite", shading=True)),
    }


def run_bench(sizes=((512, 512),), reps: int = 5, threads: int | None = None, scenes: str | None = None,
              volume_size: int = 256, telemetry=None) -> list[dict]:
    from .drivers import SingleDriver
    from .model.scene import Scene
    from .transport import SelfComm
    table = _scenes(volume_size)
    names = list(table) if not scenes else [s.strip() for s in scenes.split(",")]
    for n in names:
        if n not in table:
            from .errors import SceneError
            raise SceneError(f"unknown bench scene {n!r}; choose from {', '.join(table)}")
    cores = threads or os.cpu_count() or 1
    records = []
    for name in names:
        vol, cam, tf, kw = table[name]()
        with SingleDriver(SelfComm(), vol, threads=threads, telemetry=telemetry) as driver:
            for (w, h) in sizes:
                scene = Scene(cam, tf, w, h, **kw)
                driver.frame(scene)  # warm-up, builds macrocells
                times, samples = [], 0
                for _ in range(reps):
                    t0 = time.perf_counter()
                    img = driver.frame(scene)
                    times.append(time.perf_counter() - t0)
                    samples = img.stats["samples"]
                med = statistics.median(times)
                records.append({
                    "scene": name, "volume": repr(vol), "width": w, "height": h, "threads": cores,
                    "reps": reps, "median_s": med, "min_s": min(times), "times_s": times,
                    "samples": samples, "samples_per_s": samples / med,
                    "samples_per_s_per_core": samples / med / cores, "method": kw.get("method"),
                })
    return records


def print_table(records: list[dict]) -> None:
    print(f"{'scene':<20} {'size':>10} {'median ms':>10} {'min ms':>8} {'M samples':>10} {'M samples/s/core':>17}")
    for r in records:
        print(f"{r['scene']:<20} {str(r['width']) + 'x' + str(r['height']):>10} {r['median_s'] * 1e3:>10.1f} "
              f"{r['min_s'] * 1e3:>8.1f} {r['samples'] / 1e6:>10.2f} {r['samples_per_s_per_core'] / 1e6:>17.1f}")


def run_sort_last_bench(comm, strategies: str | None = None, sizes=((512, 512),), reps: int = 5,
                        volume_size: int = 256, threads: int | None = None, telemetry=None,
                        probe: bool = False) -> list[dict] | None:
    """Sort-last frames of the Marschner–Lobb scene per strategy and image size.

    Every rank takes its brick of the volume; per frame the records of all ranks
    are gathered, and the frame's stage times are the slowest rank's.  Returns
    the rows (on rank 0; None elsewhere): medians over ``reps`` frames after one
    warm-up frame, and the per-rank records of the last frame (for the Gantt chart).
    ``probe``: every rank also times the image kernels just before and just after
    each row's frames, all ranks at once (:func:`~.simulate.calibrate.probe_kernels`;
    the row's ``kernels``: per rank, the mean of both), and the same kernels as
    they ran inside the frames (``kernels_in_frame``: per rank, seconds per pixel
    of each kernel it ran, :mod:`~.composite.meter`), for the simulator's comparison.
    """
    from .composite import STRATEGIES, resolve
    from .composite.meter import metering
    from .drivers.sortlast import SortLastRenderer
    from .telemetry import frame_summary
    names = list(STRATEGIES) if not strategies else [s.strip() for s in strategies.split(",")]
    vol = datasets.marschner_lobb(volume_size)
    renderer = SortLastRenderer(comm, vol, telemetry=telemetry)
    cam, tf = ml_camera(), ml_bands_tf()
    rows = []
    for name in names:
        for (w, h) in sizes:
            strat = resolve(name, comm.size, w * h).name
            renderer.render(cam, tf, w, h, strategy=strat, threads=threads, sync=True)
            frames, last = [], None
            before = _probe(comm) if probe else None
            with metering() as meter:  # the kernels as they run inside these frames
                for _ in range(reps):
                    comm.barrier()
                    renderer.render(cam, tf, w, h, strategy=strat, threads=threads, sync=True)
                    recs = comm.allgather(renderer.records[-1])
                    frames.append(frame_summary(recs))
                    last = recs
            kernels = in_frame = None
            if probe:
                after = _probe(comm)
                kernels = comm.allgather({k: (before[k] + after[k]) / 2 for k in before})
                in_frame = comm.allgather(meter.rates())
            # the cores each rank may run on (one each under mpiexec -bind-to core)
            cores = comm.allgather(sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None)
            if comm.rank == 0:
                rows.append({
                    "strategy": strat, "asked": name, "ranks": comm.size, "width": w, "height": h, "reps": reps,
                    "frame_s": statistics.median(f["total"] for f in frames),
                    "render_s": statistics.median(f["render"] for f in frames),
                    "composite_s": statistics.median(f["composite"] + f["gather"] for f in frames),
                    "exchange_s": statistics.median(f["composite"] for f in frames),
                    "gather_s": statistics.median(f["gather"] for f in frames),
                    "bytes": statistics.median(f["bytes"] for f in frames),
                    "cores": cores,
                    "records": last,
                })
                if kernels is not None:
                    rows[-1]["kernels"] = kernels
                    rows[-1]["kernels_in_frame"] = in_frame
    return rows if comm.rank == 0 else None


def _probe(comm) -> dict:
    """This rank's image kernels, timed while every rank times its own."""
    from .simulate.calibrate import probe_kernels
    comm.barrier()
    return probe_kernels()


def print_sort_last_table(rows: list[dict]) -> None:
    print(f"{'strategy':<12} {'N':>3} {'size':>10} {'frame ms':>9} {'render ms':>10} {'composite ms':>13} "
          f"{'(exchange':>10} {'gather)':>8} {'MB sent':>8}")
    for r in rows:
        print(f"{r['strategy']:<12} {r['ranks']:>3} {str(r['width']) + 'x' + str(r['height']):>10} "
              f"{r['frame_s'] * 1e3:>9.1f} {r['render_s'] * 1e3:>10.1f} {r['composite_s'] * 1e3:>13.1f} "
              f"{r['exchange_s'] * 1e3:>10.1f} {r['gather_s'] * 1e3:>8.1f} {r['bytes'] / 1e6:>8.2f}")


def run_profile(sizes=((512, 512),), threads: int | None = None, volume_size: int = 256, reps: int = 3) -> list[dict]:
    """The ML scene with each task shape (tile, scanline, pixel): frame time and
    the execution profile of the render workers (median frame of ``reps``)."""
    from .drivers import SingleDriver
    from .model.scene import Scene
    from .render import TASK_SHAPES, task_shape
    from .transport import SelfComm
    vol = datasets.marschner_lobb(volume_size)
    cam, tf = ml_camera(), ml_bands_tf()
    rows = []
    with SingleDriver(SelfComm(), vol, threads=threads) as driver:
        for (w, h) in sizes:
            scene = Scene(cam, tf, w, h)
            driver.frame(scene)
            for shape in TASK_SHAPES:
                driver.tile = task_shape(shape, w)
                imgs = [driver.frame(scene) for _ in range(reps)]
                img = sorted(imgs, key=lambda i: i.stats["seconds"])[len(imgs) // 2]
                p = img.stats["profile"]
                rows.append({"shape": shape, "width": w, "height": h, "seconds": img.stats["seconds"],
                             "imbalance": p["imbalance"], "workers": p["workers"], "wall": p["wall"]})
    return rows


def print_profile(rows: list[dict]) -> None:
    print(f"{'task':<9} {'size':>10} {'frame ms':>9} {'imbalance':>10}   per worker: tasks, render / overhead / "
          f"waiting ms")
    for r in rows:
        per = "  ".join(f"{w['tasks']}: {w['render'] * 1e3:.1f}/{w['overhead'] * 1e3:.1f}/{w['waiting'] * 1e3:.1f}"
                        for w in r["workers"])
        print(f"{r['shape']:<9} {str(r['width']) + 'x' + str(r['height']):>10} {r['seconds'] * 1e3:>9.1f} "
              f"{r['imbalance'] * 100:>9.1f}%   {per}")


def run_sort_first_bench(comm, schemes: str | None = None, size=(512, 512), frames: int = 24,
                         volume_size: int = 256, mode: str = "strips", slow: dict | None = None,
                         threads: int | None = None, tile=(64, 64), telemetry=None) -> list[dict] | None:
    """An orbit of ``frames`` frames of the ML scene per sort-first scheme on this
    communicator; rows on rank 0 (None on the workers)."""
    from .drivers import sortfirst as sf
    from .model.scene import Scene
    names = list(sf.SCHEMES) if not schemes else [s.strip() for s in schemes.split(",")]
    vol = datasets.marschner_lobb(volume_size)
    tf = ml_bands_tf()
    w, h = size
    jobs = [Scene(c, tf, w, h) for c in sf.orbit(ml_camera(), frames)]
    rows = []
    sf.render_sort_first(comm, vol, jobs[:2], threads=threads, **({} if comm.size == 1 else {"mode": mode}))
    for name in names:
        comm.barrier()
        t0 = time.perf_counter()
        opts = {} if comm.size == 1 else dict(scheme=name, mode=mode, tile=tile, frames_in_flight=2)
        out = sf.render_sort_first(comm, vol, jobs, slow=slow, threads=threads, telemetry=telemetry, **opts)
        seconds = time.perf_counter() - t0
        if comm.rank != 0:
            continue
        row = {"scheme": name, "ranks": comm.size, "workers": max(1, comm.size - 1), "mode": mode,
               "width": w, "height": h, "frames": frames, "seconds": seconds, "fps": frames / seconds,
               "slow": slow or {}}
        if comm.size > 1:
            con = sf.render_sort_first.last_console
            resp = [r["response"] for r in con.records]
            row["response_s"] = statistics.median(resp)
            workers = con.workers
            row["shares"] = {str(wk): statistics.mean(r["share_pixels"][wk] for r in con.records) for wk in workers}
            row["idle_s"] = {str(wk): con.worker_stats.get(wk, {}).get("idle", float("nan")) for wk in workers}
            row["busy_s"] = {str(wk): con.worker_stats.get(wk, {}).get("busy", float("nan")) for wk in workers}
        else:
            row["response_s"] = seconds / frames
            row["shares"] = {"0": 1.0}
        rows.append(row)
        del out
    return rows if comm.rank == 0 else None


def _with_speedup(rows: list[dict]) -> list[dict]:
    """Speedup against one process rendering alone (the N = 1 rows, averaged),
    efficiency = speedup / rendering workers."""
    ones = [r["fps"] for r in rows if r["ranks"] == 1]
    base = statistics.mean(ones) if ones else min(r["fps"] for r in rows)
    out = []
    for r in rows:
        r = dict(r)
        r["speedup"] = r["fps"] / base
        r["efficiency"] = r["speedup"] / r["workers"]
        out.append(r)
    return out


def print_sort_first_table(rows: list[dict]) -> None:
    rows = _with_speedup(rows)
    print(f"{'scheme':<10} {'N':>2} {'workers':>7} {'fps':>7} {'speedup':>8} {'efficiency':>10} {'response ms':>11}"
          f"  share per worker")
    for r in rows:
        shares = " ".join(f"{k}:{v:.2f}" for k, v in r["shares"].items())
        print(f"{r['scheme']:<10} {r['ranks']:>2} {r['workers']:>7} {r['fps']:>7.2f} {r['speedup']:>8.2f} "
              f"{r['efficiency']:>10.2f} {r['response_s'] * 1e3:>11.1f}  {shares}")


def sort_first_curves(rows: list[dict]) -> str:
    """Frame rate, speedup and efficiency against the number of ranks, one line per scheme (SVG)."""
    from .telemetry import curves_svg, stack_svg
    rows = _with_speedup(rows)
    charts = []
    for key, label in (("fps", "frames per second"), ("speedup", "speedup"), ("efficiency", "efficiency")):
        series: dict[str, list] = {}
        for r in rows:
            series.setdefault(r["scheme"], []).append((r["ranks"], r[key]))
        charts.append(curves_svg(series, "ranks (N; rank 0 is the console)", label, f"sort-first: {label}"))
    return stack_svg(charts)


def run_series_bench(comm, steps: int = 32, volume_size: int = 96, size=(256, 256), parallel: str = "sort-last",
                     folder: str | None = None, threads: int | None = None, telemetry=None) -> list[dict] | None:
    """A time series stored as one .npy file per step, rendered with every group
    count L that divides N, then with ``--groups auto``; rows on rank 0."""
    import tempfile
    import numpy as np
    from .io.series import open_series
    from .drivers import series as ts
    own = None
    if comm.rank == 0:
        own = folder or tempfile.mkdtemp(prefix="diaphane-series-")
        arr = datasets.time_varying_array(volume_size, steps)
        for t in range(steps):
            np.save(os.path.join(own, f"step_{t:04d}.npy"), arr[t])
        del arr
    folder = comm.bcast(own, 0)
    series = open_series(os.path.join(folder, "step_*.npy"))
    tf = TransferFunction.preset("inferno", series.value_range(), "ramp", 0.25)
    s = 2.0 / (volume_size - 1)
    cam = Camera.fit(type("D", (), {"bounds": ((0.0,) * 3, tuple((n - 1) * 1.0 for n in series.dims))})(), 30, 20)
    w, h = size
    rows = []
    ts.render_series(comm, series, cam, tf, w, h, groups=1, parallel=parallel, steps=[0, 1], threads=threads)
    for L in [g for g in range(1, comm.size + 1) if comm.size % g == 0]:
        comm.barrier()
        res = ts.render_series(comm, series, cam, tf, w, h, groups=L, parallel=parallel, threads=threads,
                               telemetry=telemetry)
        if comm.rank == 0:
            rows.append(dict(res.summary(), chosen=False, parallel=parallel, ranks=comm.size))
    probe = ts.choose_groups(comm, series, cam, tf, w, h, parallel=parallel)
    comm.barrier()
    res = ts.render_series(comm, series, cam, tf, w, h, groups=probe["choice"], parallel=parallel, threads=threads)
    if comm.rank == 0:
        best = next(c for c in probe["candidates"] if c["groups"] == probe["choice"])
        rows.append(dict(res.summary(), chosen=True, parallel=parallel, ranks=comm.size,
                         predicted_overall=best["predicted_overall"], predicted_startup=best["predicted_startup"],
                         probe={k: v for k, v in probe.items() if k != "candidates"},
                         candidates=probe["candidates"]))
        import shutil
        if own is not None and own != folder:
            shutil.rmtree(own, ignore_errors=True)
    _ = s
    return rows if comm.rank == 0 else None


def print_series_table(rows: list[dict]) -> None:
    print(f"{'L':>3} {'overall s':>10} {'start-up s':>11} {'mean delay ms':>14} {'worst delay ms':>15}")
    for r in rows:
        tag = "  <- --groups auto" if r["chosen"] else ""
        print(f"{r['groups']:>3} {r['overall']:>10.2f} {r['startup_latency']:>11.3f} {r['mean_delay'] * 1e3:>14.1f} "
              f"{r['worst_delay'] * 1e3:>15.1f}{tag}")
    for r in rows:
        if r["chosen"]:
            print(f"auto chose L = {r['groups']}: predicted overall {r['predicted_overall']:.2f} s, start-up "
                  f"{r['predicted_startup']:.3f} s; measured {r['overall']:.2f} s, {r['startup_latency']:.3f} s")


def series_curves(rows: list[dict]) -> str:
    from .telemetry import curves_svg, stack_svg
    plain = [r for r in rows if not r["chosen"]]
    charts = []
    for key, label, scale in (("overall", "overall time (s)", 1.0), ("startup_latency", "start-up latency (s)", 1.0),
                              ("mean_delay", "inter-frame delay (ms)", 1e3)):
        series = {"measured": [(r["groups"], r[key] * scale) for r in plain]}
        if key == "mean_delay":
            series["worst"] = [(r["groups"], r["worst_delay"] * scale) for r in plain]
        charts.append(curves_svg(series, "processor groups L", label, f"time series: {label}"))
    return stack_svg(charts)


def run_balance_bench(comm, path: str = "zoom-in", balances=("static", "dynamic"), cost: str = "time",
                      size=(512, 512), volume_size: int = 256, threads: int | None = None, telemetry=None,
                      elevation: float = 20.0) -> list[dict] | None:
    """The classic zoom experiments of view-dependent balancing: the frames of a
    camera path (``zoom-in``, ``zoom-out``, ``orbit``) over the Marschner–Lobb
    scene with each balance, one sort-last driver per balance; per frame the
    slowest rank's frame time, every rank's render seconds and samples, the
    imbalance (max/mean of the balanced cost) and the bytes moved.  Rows on rank 0."""
    from .drivers import SortLastDriver
    from .model.paths import camera_path
    from .model.scene import Scene
    vol = datasets.marschner_lobb(volume_size)
    tf = ml_bands_tf()
    cams = camera_path(path, vol, Camera.fit(vol, 30, elevation, aspect=size[0] / size[1]), aspect=size[0] / size[1])
    scenes = [Scene(c, tf, size[0], size[1]) for c in cams]
    rows = []
    for balance in balances:
        with SortLastDriver(comm, vol, balance=balance, balance_cost=cost, threads=threads,
                            telemetry=telemetry) as driver:
            driver.frame(scenes[0].replace(width=16, height=16))  # macrocells, outside the timing
            recs: list = []
            driver.frames(scenes, on_frame=lambda fr: recs.append(fr.records))
        if comm.rank != 0:
            continue
        for i, fr in enumerate(recs):
            fr = sorted(fr, key=lambda r: r["rank"])
            rows.append({"balance": balance, "path": path, "frame": i, "ranks": comm.size, "cost": cost,
                         "frame_s": max(r["total"] for r in fr), "render_s": [r["render"] for r in fr],
                         "samples": [r["samples"] for r in fr], "imbalance": fr[0]["imbalance"],
                         "imbalance_samples": fr[0]["imbalance_samples"],
                         "bytes_moved": sum(r.get("bytes_moved", 0) for r in fr),
                         "bricks": [r["brick"] for r in fr]})
    return rows if comm.rank == 0 else None


def print_balance_table(rows: list[dict]) -> None:
    by = {}
    for r in rows:
        by.setdefault(r["balance"], []).append(r)
    names = list(by)
    print(f"{'frame':>5} " + " ".join(f"{b + ' ms':>12} {b + ' imb':>12}" for b in names))
    for i in range(max(len(v) for v in by.values())):
        cells = []
        for b in names:
            r = by[b][i]
            cells.append(f"{r['frame_s'] * 1e3:>12.1f} {r['imbalance']:>12.2f}")
        print(f"{i:>5} " + " ".join(cells))
    for b in names:
        v = by[b]
        print(f"{b}: median frame {statistics.median(r['frame_s'] for r in v) * 1e3:.1f} ms, last imbalance "
              f"{v[-1]['imbalance']:.2f}, bytes moved {sum(r['bytes_moved'] for r in v) / 1e6:.2f} MB")


def balance_plot(rows: list[dict]) -> str:
    """Per-rank render time per frame, one chart per balance, side by side (SVG)."""
    from .telemetry import curves_svg, row_svg
    charts = []
    for balance in dict.fromkeys(r["balance"] for r in rows):
        v = [r for r in rows if r["balance"] == balance]
        series = {f"rank {k}": [(r["frame"], r["render_s"][k] * 1e3) for r in v] for k in range(v[0]["ranks"])}
        charts.append(curves_svg(series, f"frame of the {v[0]['path']} path", "render ms",
                                 f"{balance}: per-rank render time"))
    return row_svg(charts)

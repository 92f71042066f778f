"""``diaphane bench --mesh FILE --threads 1,2,...``: cell projection against
the number of threads.

For each thread count: one warm-up frame, then ``reps`` frames; the median
frame gives the time, the speedup T1 / Tn against one thread, and its
execution profile in the classic categories (start-up, rendering,
synchronisation, waiting for ready cells, end-of-frame imbalance, as shares
of threads × wall time), the task-length histogram and the mean task length
(which grows with the thread count as threads contend for memory and cache).
Compare ratios from the same run: machines are shared and noisy.
"""

from __future__ import annotations

from typing import Sequence

from ..model.camera import Camera
from ..model.scene import Scene
from ..model.transfer import TransferFunction
from .mesh import Mesh

CATEGORIES = ("startup", "render", "sync", "wait", "imbalance")


def run_mesh_bench(mesh: Mesh, threads: Sequence[int] = (1, 2), size=(512, 512), reps: int = 5,
                   method: str = "composite", unit_distance: float | None = None) -> list[dict]:
    from ..drivers import SingleDriver
    from ..transport import SelfComm
    w, h = size
    cam = Camera.fit(mesh, 30, 20, aspect=w / h)
    tf = TransferFunction.preset("viridis", mesh.value_range, "ramp", 0.3)
    scene = Scene(cam, tf, w, h, method=method, unit_distance=unit_distance)
    rows = []
    for n in threads:
        with SingleDriver(SelfComm(), mesh, threads=n) as driver:
            driver.frame(scene)
            frames = [driver.frame(scene) for _ in range(reps)]
        frames.sort(key=lambda im: im.stats["seconds"])
        med = frames[len(frames) // 2]
        prof = med.stats["profile"]
        rows.append({"threads": n, "width": w, "height": h, "method": method, "reps": reps,
                     "frame_s": med.stats["seconds"], "times_s": [f.stats["seconds"] for f in frames],
                     "cells": med.stats["cells"], "kept": med.stats["kept"], "segments": med.stats["segments"],
                     "gap_edges": med.stats["gap_edges"], "cycles": med.stats["cycles"],
                     "shares": prof["shares"], "tasks": prof["tasks"], "mean_task_s": prof["mean_task"],
                     "histogram": prof["histogram"], "per_thread": prof["threads"]})
    base = next((r["frame_s"] for r in rows if r["threads"] == 1), rows[0]["frame_s"] * rows[0]["threads"])
    for r in rows:
        r["speedup"] = base / r["frame_s"]
        r["efficiency"] = r["speedup"] / r["threads"]
    return rows


def print_mesh_bench(rows: list[dict]) -> None:
    r0 = rows[0]
    print(f"{r0['cells']} tetrahedra ({r0['kept']} in view), {r0['width']}x{r0['height']} {r0['method']}, "
          f"{r0['segments'] / 1e6:.2f} M segments, {r0['gap_edges']} gap edges, {r0['cycles']} cycles")
    print("execution profile: shares of threads x wall time")
    print(f"{'threads':>7} {'frame ms':>9} {'speedup':>8} {'eff.':>5} {'task us':>8}  "
          + "  ".join(f"{c:>9}" for c in CATEGORIES))
    for r in rows:
        shares = "  ".join(f"{100 * r['shares'][c]:>8.1f}%" for c in CATEGORIES)
        print(f"{r['threads']:>7} {r['frame_s'] * 1e3:>9.1f} {r['speedup']:>8.2f} {r['efficiency']:>5.2f} "
              f"{r['mean_task_s'] * 1e6:>8.2f}  {shares}")
    print("task length histogram (tasks per power-of-two bin of ns):")
    lo = min((i for r in rows for i, c in enumerate(r["histogram"]) if c), default=0)
    hi = max((i for r in rows for i, c in enumerate(r["histogram"]) if c), default=0)
    print(f"{'threads':>7} " + " ".join(f"{_ns(2 ** i):>7}" for i in range(lo, hi + 1)))
    for r in rows:
        print(f"{r['threads']:>7} " + " ".join(f"{r['histogram'][i]:>7}" for i in range(lo, hi + 1)))


def _ns(v: int) -> str:
    if v >= 1_000_000:
        return f"{v // 1_000_000}ms"
    if v >= 1000:
        return f"{v // 1000}us"
    return f"{v}ns"

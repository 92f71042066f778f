"""Before trusting the model at scale: the composite times of real ``mpiexec``
runs here (``diaphane bench --parallel sort-last``) against the same frames
simulated on this machine's platform (one host, its cores, the measured MPI
latency and bandwidth).

The simulated frame is the benchmark's own (Marschner–Lobb, its camera, its
transfer function), with the rectangles, covered pixels and samples of the
partial images the ranks really render; only the compositing is modelled.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from typing import Sequence

from ..errors import DiaphaneError
from .model import Costs


def bench_frame(n: int, size: tuple[int, int], volume_size: int = 256):
    """The frame ``diaphane bench --parallel sort-last`` renders on ``n`` ranks,
    as the simulator sees it (measured rectangles, coverage and samples)."""
    from .. import datasets
    from ..bench import ml_bands_tf, ml_camera
    from ..model.scene import Scene
    from ..model.volume import Brick
    from ..render.api import render_scene_partial
    from .. import _native
    from .geometry import FrameGeometry
    vol = datasets.marschner_lobb(volume_size)
    cam = ml_camera()
    geom = FrameGeometry(vol.dims, n, size, spacing=vol.spacing, origin=vol.origin, camera=cam)
    scene = Scene(cam, ml_bands_tf(), size[0], size[1])
    rects, active, samples = [], [], []
    for owned in geom.tree.leaves:
        b = Brick.of(vol, owned, shading=True)
        lo, hi = b.bounds
        r = _native.box_rect(cam.native(), size[0], size[1], lo, hi)
        part = render_scene_partial(b, scene, rect=r)
        rects.append(part.bbox or (0, 0, 0, 0))
        active.append(part.active_pixels)
        samples.append(part.stats["samples"])
    return geom.measured(rects, active, samples)


def real(ns: Sequence[int], sizes: Sequence[tuple[int, int]], strategies: Sequence[str], reps: int = 5,
         volume_size: int = 256, timeout: float = 900.0, probe: bool = False,
         bind: bool = False) -> list[dict]:
    """Rows of ``mpiexec -n N diaphane bench --parallel sort-last`` for each N
    (``probe``: with every rank's image kernels timed beside each row's frames,
    ``--probe-kernels``; ``bind``: each rank held on one core, ``-bind-to core``,
    so that the kernels a rank's probe timed are those of the core it composites on)."""
    mpiexec = os.path.join(os.path.dirname(sys.executable), "mpiexec")
    if not os.path.exists(mpiexec):
        raise DiaphaneError(f"no mpiexec beside {sys.executable} (pip install mpi4py mpich)")
    rows = []
    for n in ns:
        with tempfile.TemporaryDirectory() as tmp:
            out = os.path.join(tmp, "bench.json")
            cmd = [mpiexec, *(["-bind-to", "core"] if bind else []), "-n", str(n), sys.executable, "-m", "diaphane",
                   "bench", "--parallel", "sort-last",
                   "--sizes", ",".join(f"{w}x{h}" for w, h in sizes), "--strategies", ",".join(strategies),
                   "--reps", str(reps), "--volume-size", str(volume_size), "--json", out]
            if probe:
                cmd.append("--probe-kernels")
            env = dict(os.environ, RAYON_NUM_THREADS=str(max(1, (os.cpu_count() or 1) // n)))
            res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
            if res.returncode != 0:
                raise DiaphaneError(f"mpiexec -n {n} bench failed: {(res.stderr or res.stdout).strip()[-400:]}")
            with open(out) as fh:
                got = json.load(fh)["rows"]
        for r in got:
            r.pop("records", None)
        rows += got
    return rows


def rank_costs(costs: Costs, kernels: Sequence[dict] | None) -> list[Costs] | None:
    """``costs`` with each rank's probed image kernels (a real row's ``kernels``) in place."""
    if not kernels:
        return None
    from dataclasses import replace
    from .calibrate import PIXEL_KERNELS
    return [replace(costs, **{k: max(float(v), 1e-12) for k, v in kr.items() if k in PIXEL_KERNELS}) for kr in kernels]


def _simulated(costs: Costs, n: int, sizes, strategies, volume_size: int, cores: int,
               kernels: dict | None = None) -> list[dict]:
    from .actors import Simulation
    from .platforms import local
    from .run import sort_last_phase
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        plat = local(costs, cores, tmp)
        phases, meta = [], []
        for size in sizes:
            geom = bench_frame(n, tuple(size), volume_size)
            for s in strategies:
                own = rank_costs(costs, (kernels or {}).get((s, tuple(size))))
                phases.append(sort_last_phase(geom, s, costs, s, rank_costs=own))
                meta.append((s, tuple(size)))
        results = Simulation(plat.path, list(plat.hosts), costs, plat.cores, polling=True).run(phases)
    for (s, size), res in zip(meta, results):
        st = res.stages
        rows.append({"strategy": s, "ranks": n, "width": size[0], "height": size[1],
                     "composite_s": st.get("composite", 0.0) + st.get("gather", 0.0),
                     "exchange_s": st.get("composite", 0.0), "gather_s": st.get("gather", 0.0)})
    return rows


#: how :func:`simulated` prices a rank's image kernels from a real row
PRICINGS = ("in-frame", "probe")


def row_kernels(row: dict, pricing: str = "in-frame") -> list[dict] | None:
    """Each rank's image kernels for a real row: as probed beside its frames
    (``probe``), or (``in-frame``) as they ran inside them where the frames ran
    them (:mod:`diaphane.composite.meter`), the probe's for the others.  The
    frames' blend has one rate over their sizes, so it stands for both of the
    model's blend constants."""
    if pricing not in PRICINGS:
        raise DiaphaneError(f"unknown pricing {pricing!r}; choose one of {', '.join(PRICINGS)}")
    probed = row.get("kernels")
    if not probed:
        return None
    if pricing == "probe" or not row.get("kernels_in_frame"):
        return probed
    out = []
    for p, f in zip(probed, row["kernels_in_frame"]):
        k = dict(p, **f)
        if "blend_pixel" in f:
            k["blend_large_pixel"] = f["blend_pixel"]
        out.append(k)
    return out


def simulated(costs: Costs, ns: Sequence[int], sizes, strategies, volume_size: int = 256,
              cores: int | None = None, real_rows: Sequence[dict] | None = None,
              pricing: str = "in-frame") -> list[dict]:
    """The same frames on this machine's platform (one engine per N, each in its own process).
    ``real_rows`` with ``kernels`` (:func:`real` with ``probe``): each rank's image kernels
    from that row's real frames replace the calibration's (:func:`row_kernels`)."""
    from .run import in_process
    cores = cores or os.cpu_count() or 1
    rows = []
    for n in ns:
        kernels = {(r["strategy"], (r["width"], r["height"])): row_kernels(r, pricing)
                   for r in (real_rows or []) if r["ranks"] == n and r.get("kernels")}
        rows += in_process(_simulated, costs, int(n), [tuple(s) for s in sizes], list(strategies), volume_size,
                           int(cores), kernels or None)
    return rows


def join(real_rows: list[dict], sim_rows: list[dict]) -> list[dict]:
    """One row per (strategy, N, size): measured and simulated composite seconds, and their ratio."""
    sim = {(r["strategy"], r["ranks"], r["width"], r["height"]): r for r in sim_rows}
    out = []
    for r in real_rows:
        k = (r["strategy"], r["ranks"], r["width"], r["height"])
        if k in sim:
            s = sim[k]
            out.append({"strategy": k[0], "ranks": k[1], "width": k[2], "height": k[3],
                        "real_s": r["composite_s"], "sim_s": s["composite_s"],
                        "ratio": s["composite_s"] / r["composite_s"] if r["composite_s"] > 0 else float("nan")})
    return out


def markdown(rows: list[dict]) -> str:
    out = ["| strategy | N | image | measured composite ms | simulated ms | simulated / measured |",
           "|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['strategy']} | {r['ranks']} | {r['width']}x{r['height']} | {r['real_s'] * 1e3:.1f} | "
                   f"{r['sim_s'] * 1e3:.1f} | {r['ratio']:.2f} |")
    return "\n".join(out)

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
from .camera import Camera
from .transfer import TransferFunction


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
              volume_size: int = 256) -> list[dict]:
    from .render import render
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
        for (w, h) in sizes:
            render(vol, cam, tf, w, h, threads=threads, **kw)  # warm-up, builds macrocells
            times, samples = [], 0
            for _ in range(reps):
                t0 = time.perf_counter()
                img = render(vol, cam, tf, w, h, threads=threads, **kw)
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

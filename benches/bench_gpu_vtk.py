"""diaphane's GPU backend against VTK's GPU ray caster on the same device, in one run.

Without a GPU both run on the CPU through Mesa: diaphane's Vulkan compute
shader on lavapipe, VTK's ``vtkGPUVolumeRayCastMapper`` (OpenGL) on llvmpipe,
the same kind of software device (Mesa's gallivm, the same threads).  On a
machine with a GPU both run on it.

Scene A of issue 15: Marschner-Lobb 256^3 float32 on [-1, 1]^3, colour (0, 0.23,
0.30, 0.75), (0.5, 0.87, 0.87, 0.87), (1, 0.71, 0.02, 0.15), opacity per voxel
spacing (0, 0), (0.40, 0), (0.50, 0.20), (0.60, 0), (0.85, 0), (1.0, 0.05), samples
every half voxel, perspective 30 degrees, focal point at the origin, up +z,
distance 7, elevation 30 degrees, an orbit of 8 azimuths, early termination at
the defaults (diaphane 0.99; VTK its own).

What is measured (benches/README.md has the reasoning):

- frame times, the two renderers interleaved view by view (the order flips
  every view, A B B A ...), after one untimed warm-up frame each (uploads,
  shader compilation): diaphane the wall time of ``diaphane.render(...,
  renderer="gpu")`` from Python, the image in host memory, with its own split
  into upload / dispatch / readback; VTK ``Render()`` plus reading the RGBA
  image back.  Medians over the orbit; the headline is diaphane / VTK.
- image agreement: diaphane's GPU image against its CPU image of the same view,
  on premultiplied RGBA (max and mean |difference|), with early termination at
  the default (as timed) and off (the tests' tolerance, max <= 2e-4, mean <=
  2e-5, applies there; the pixels over 2e-4 are counted: a lattice point within
  float32 rounding of the domain's faces, ~1e-4 voxel here, is taken by one
  renderer and not the other); and the mean difference to VTK's image in 8-bit
  units.
- ``--slices``: the same orbit with ``renderer="gpu-slices"`` beside GPU ray
  casting (time, and PSNR of both against a fine CPU reference), the table of
  docs/gpu.md.

Usage::

    .venv/bin/python benches/bench_gpu_vtk.py --sizes 512 --views 8
    .venv/bin/python benches/bench_gpu_vtk.py --sizes 512 --views 8 --slices --no-vtk
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import diaphane  # noqa: E402
from diaphane.datasets import marschner_lobb_array  # noqa: E402
from diaphane.render import gpu_info, gpu_unavailable_reason  # noqa: E402

N = 256
STEP = 0.5
COLORS = ((0.0, 0.23, 0.30, 0.75), (0.5, 0.87, 0.87, 0.87), (1.0, 0.71, 0.02, 0.15))
OPACITIES = ((0.0, 0.0), (0.40, 0.0), (0.50, 0.20), (0.60, 0.0), (0.85, 0.0), (1.0, 0.05))


def scene_a():
    arr = np.empty((N, N, N), np.float32)
    marschner_lobb_array(N, np.float32, out=arr)
    s = 2.0 / (N - 1)
    vol = diaphane.Volume(arr, spacing=(s, s, s), origin=(-1.0, -1.0, -1.0))
    tf = diaphane.TransferFunction(colors=list(COLORS), opacities=list(OPACITIES), domain=(0.0, 1.0))
    return arr, vol, tf


def orbit(views: int, distance: float = 7.0, elevation: float = 30.0):
    el = math.radians(elevation)
    out = []
    for i in range(views):
        az = 2.0 * math.pi * i / views
        pos = (distance * math.cos(el) * math.sin(az), -distance * math.cos(el) * math.cos(az), distance * math.sin(el))
        out.append(diaphane.Camera(pos, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), fov=30.0))
    return out


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def rgb8(rgba: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(np.clip(rgba[..., :3], 0.0, 1.0) * 255.0), 0, 255).astype(np.uint8)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * math.log10(255.0 ** 2 / mse)


def median(xs) -> float:
    return float(np.median(np.asarray(xs, dtype=np.float64)))


def bench_vtk(arr, vol, tf, cams, size: int, use_vtk: bool) -> dict:
    s = vol.spacing[0]
    vtk = None
    if use_vtk:
        from vtk_gpu_peer import VtkGpuScene
        vtk = VtkGpuScene(arr, vol.spacing, vol.origin, COLORS, OPACITIES, threads=os.cpu_count() or 1)
    gpu = lambda cam: diaphane.render(vol, cam, tf, size, size, step=STEP, renderer="gpu")  # noqa: E731
    # warm-up: uploads, pipeline compilation, VTK's shader build
    gpu(cams[0])
    if vtk is not None:
        vtk.set_view(cams[0], size, size, STEP * s)
        vtk.frame()
    d_wall, v_wall, split, agree, agree_vtk = [], [], [], [], []
    for i, cam in enumerate(cams):
        order = ("d", "v") if i % 2 == 0 else ("v", "d")
        for who in order:
            if who == "d":
                img, secs = timed(lambda: gpu(cam))
                d_wall.append(secs)
                g = img.stats["gpu"]
                split.append((g["upload_seconds"], g["dispatch_seconds"], g["readback_seconds"]))
            elif vtk is not None:
                vtk.set_view(cam, size, size, STEP * s)
                v_wall.append(vtk.frame()["wall"])
        cpu = diaphane.render(vol, cam, tf, size, size, step=STEP)
        d = np.abs(img.rgba - cpu.rgba)
        agree.append((float(d.max()), float(d.mean())))
        if vtk is not None:
            agree_vtk.append(float(np.mean(np.abs(rgb8(img.rgba).astype(np.int16) - rgb8(vtk.rgba()).astype(np.int16)))))
    # exactness: early termination off, one view, against the CPU
    ex_gpu = diaphane.render(vol, cams[1], tf, size, size, step=STEP, early_termination=None, renderer="gpu")
    ex_cpu = diaphane.render(vol, cams[1], tf, size, size, step=STEP, early_termination=None)
    dx = np.abs(ex_gpu.rgba - ex_cpu.rgba)
    row = {
        "size": size,
        "views": len(cams),
        "diaphane_gpu_ms": median(d_wall) * 1e3,
        "upload_ms": median([u for u, _, _ in split]) * 1e3,
        "dispatch_ms": median([x for _, x, _ in split]) * 1e3,
        "readback_ms": median([r for _, _, r in split]) * 1e3,
        "timed_with": img.stats["gpu"]["timed_with"],
        "frame_allocations": img.stats["gpu"]["frame_allocations"],
        "samples": img.stats["samples"],
        "vs_cpu_ert_max": max(a for a, _ in agree),
        "vs_cpu_ert_mean": max(m for _, m in agree),
        "vs_cpu_exact_max": float(dx.max()),
        "vs_cpu_exact_mean": float(dx.mean()),
        "vs_cpu_exact_pixels_over_2e-4": int(np.count_nonzero(dx.max(axis=2) > 2e-4)),
        "frames_ms": [t * 1e3 for t in d_wall],
    }
    if vtk is not None:
        row.update({"vtk_gpu_ms": median(v_wall) * 1e3, "ratio": median(d_wall) / median(v_wall),
                    "vs_vtk_mean_8bit": max(agree_vtk), "vtk_frames_ms": [t * 1e3 for t in v_wall]})
    return row


def bench_slices(vol, tf, cams, size: int) -> list[dict]:
    """GPU ray casting and slicing over the orbit: time and PSNR against a fine
    CPU reference (step 0.05 voxel, early termination off), at steps 0.5 and 1."""
    rows = []
    refs = [rgb8(diaphane.render(vol, cam, tf, size, size, step=0.05, early_termination=None).rgba) for cam in cams]
    # slicing has no early termination: ray casting is shown with it (the
    # default) and without (the same integral as slicing)
    kinds = (("gpu", 0.99), ("gpu", None), ("gpu-slices", None))
    for step in (0.5, 1.0):
        for renderer, et in kinds:
            def one(cam):
                return diaphane.render(vol, cam, tf, size, size, step=step, early_termination=et, renderer=renderer)
            one(cams[0])
            times, psnrs = [], []
            for cam, ref in zip(cams, refs):
                img, secs = timed(lambda: one(cam))
                times.append(secs)
                psnrs.append(psnr(rgb8(img.rgba), ref))
            rows.append({"renderer": renderer, "early_termination": et, "step": step, "size": size,
                         "ms": median(times) * 1e3, "psnr_db": median(psnrs)})
            print(json.dumps(rows[-1]), flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="512", help="square image sizes, comma-separated")
    ap.add_argument("--views", type=int, default=8, help="azimuths of the orbit")
    ap.add_argument("--no-vtk", action="store_true", help="leave VTK out")
    ap.add_argument("--slices", action="store_true", help="also compare gpu-slices with GPU ray casting")
    ap.add_argument("--json", default=None, help="write every number here")
    args = ap.parse_args(argv)
    info = gpu_info()
    if info is None:
        print(f"no GPU adapter: {gpu_unavailable_reason()}")
        return 2
    print(f"diaphane: {info['name']} ({info['backend']}, {info['device_type']}); "
          f"machine: {platform.machine()}, {os.cpu_count()} CPUs", flush=True)
    arr, vol, tf = scene_a()
    cams = orbit(args.views)
    out = {"adapter": info, "rows": [], "slices": []}
    for size in (int(s) for s in args.sizes.split(",")):
        row = bench_vtk(arr, vol, tf, cams, size, not args.no_vtk)
        out["rows"].append(row)
        brief = {k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items() if not k.endswith("frames_ms")}
        print(json.dumps(brief), flush=True)
        if args.slices:
            out["slices"] += bench_slices(vol, tf, cams, size)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())

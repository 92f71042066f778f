"""GPU backend against the CPU backend, and the prepared check for a real GPU.

    .venv/bin/python benches/bench_gpu.py                       # any adapter: GPU vs CPU, ML 256³ at 512²
    python benches/bench_gpu.py --require-gpu --sizes 512,1024 --image 1024 --frames 30

The first form runs here on Mesa's lavapipe (a Vulkan device on the CPU) and
reports the ratio, no target.  The second is the check for a GPU machine
without network: install the wheel built beforehand (``pip install
--no-index dist/diaphane-*.whl numpy``), run it, and it prints the adapter,
refuses to report when the adapter is a CPU device, generates Marschner–Lobb
volumes slab by slab (never through a full-size float64 temporary), and
measures frames per second at 1024² with early termination and empty-space
skipping on, with the CPU benchmark's camera (target: 60 frames/s for 1024³ on
one H100).  It prints the three parts of a frame: upload (once per volume),
dispatch (the GPU time of the passes, timestamp queries) and readback (the
bounding rectangle of the non-empty pixels into host memory), and the wall
time of the whole render call.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import numpy as np

import diaphane
from diaphane.bench import ml_bands_tf, ml_camera
from diaphane.datasets import marschner_lobb_array
from diaphane.render import gpu_info, gpu_unavailable_reason


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="256", help="Marschner-Lobb sizes (comma-separated)")
    ap.add_argument("--image", type=int, default=512)
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--require-gpu", action="store_true", help="refuse to report on a CPU device")
    ap.add_argument("--no-cpu", action="store_true", help="skip the CPU comparison (large volumes)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    info = gpu_info()
    if info is None:
        print(f"no GPU adapter: {gpu_unavailable_reason()}")
        return 2
    print(f"adapter: {info['name']} ({info['backend']}, {info['device_type']}); max 3D texture "
          f"{info['max_texture_3d']}, float32-filterable {info['float32_filterable']}, timestamps {info['timestamps']}")
    if args.require_gpu and info["is_cpu"]:
        print("refusing to report: the adapter is a CPU device, not a GPU")
        return 3
    tf, cam = ml_bands_tf(), ml_camera()
    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        t0 = time.perf_counter()
        arr = np.empty((n, n, n), np.float32)
        marschner_lobb_array(n, np.float32, out=arr)  # slab by slab
        s = 2.0 / (n - 1)
        vol = diaphane.Volume(arr, spacing=(s, s, s), origin=(-1, -1, -1))
        gen = time.perf_counter() - t0
        w = h = args.image
        first = diaphane.render(vol, cam, tf, w, h, renderer="gpu")  # upload, pipeline compile
        wall, gpu, readback = [], [], []
        for _ in range(args.frames):
            t1 = time.perf_counter()
            img = diaphane.render(vol, cam, tf, w, h, renderer="gpu")
            wall.append(time.perf_counter() - t1)
            gpu.append(img.stats["gpu"]["dispatch_seconds"])
            readback.append(img.stats["gpu"]["readback_seconds"])
        row = {"n": n, "image": w, "generate_s": gen, "upload_s": first.stats["gpu"]["upload_seconds"],
               "dispatch_ms_median": statistics.median(gpu) * 1e3,
               "readback_ms_median": statistics.median(readback) * 1e3,
               "wall_ms_median": statistics.median(wall) * 1e3,
               "fps_dispatch": 1 / statistics.median(gpu), "fps_wall": 1 / statistics.median(wall),
               "timed_with": img.stats["gpu"]["timed_with"], "format": img.stats["gpu"]["format"],
               "bricks": img.stats["gpu"]["bricks"], "samples": img.stats["samples"]}
        if not args.no_cpu:
            diaphane.render(vol, cam, tf, w, h)
            cpu = []
            for _ in range(max(3, args.frames // 3)):
                t1 = time.perf_counter()
                diaphane.render(vol, cam, tf, w, h)
                cpu.append(time.perf_counter() - t1)
            ref = diaphane.render(vol, cam, tf, w, h)
            row["cpu_ms_median"] = statistics.median(cpu) * 1e3
            row["gpu_over_cpu_wall"] = row["wall_ms_median"] / row["cpu_ms_median"]
            row["max_abs_diff_vs_cpu"] = float(np.abs(ref.rgba - img.rgba).max())
        rows.append(row)
        print(f"{n}^3 at {w}x{h}: upload {row['upload_s']:.2f} s (once), dispatch {row['dispatch_ms_median']:.1f} ms, "
              f"readback {row['readback_ms_median']:.2f} ms, wall {row['wall_ms_median']:.1f} ms per frame "
              f"({row['fps_wall']:.1f} fps; dispatch alone {row['fps_dispatch']:.1f} fps)")
        print(json.dumps(row))
        del vol, arr
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"adapter": info, "rows": rows}, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())

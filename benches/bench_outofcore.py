"""Out-of-core rendering against in-core: time per sample (docs/out-of-core.md).

    .venv/bin/python benches/bench_outofcore.py --size 512 --budgets 64,1024 --reps 5

Writes a volume of SIZE³ uint16 as zstd Zarr chunks of 64³ (once, under
--out), then renders the same frames (early termination off, 512² image)
in core — the whole volume read into memory first — and out of core with
each budget (MiB), interleaved frame by frame so both see the same machine
load, timed in wall-clock seconds and in CPU seconds of the process (all its
threads: rendering, reading and decompressing), the second being steadier on
a shared machine.  A budget smaller than the volume reads the bricks that are not cached
each frame (at most once); one that holds it reads nothing after the first
frame.  Reports the median frame time, seconds per sample and the ratio to
in-core, with the bricks read and the seconds spent reading per frame.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "python"))


def make_store(path: str, n: int) -> None:
    from diaphane.datasets import write_chunked_field
    if not os.path.exists(os.path.join(path, ".zarray")):
        write_chunked_field(path, n)


def main() -> int:
    import diaphane
    from diaphane.drivers import SingleDriver
    from diaphane.io import open_source
    from diaphane.model.scene import Scene
    from diaphane.transport import SelfComm
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--budgets", default="64,1024")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--image", type=int, default=512)
    ap.add_argument("--out", default=os.path.join(ROOT, "bench-results", "outofcore"))
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"vol{args.size}.zarr")
    make_store(path, args.size)
    src = open_source(path)
    t0 = time.perf_counter()
    vol = src.volume(0)
    load_s = time.perf_counter() - t0
    cam = diaphane.Camera.fit(vol, 40, 25)
    tf = diaphane.TransferFunction.preset("viridis", vol.value_range, "ramp", 0.05)
    scene = Scene(cam, tf, args.image, args.image, early_termination=None)
    drivers = {"in-core": SingleDriver(SelfComm(), vol)}
    for b in args.budgets.split(","):
        drivers[f"{b} MiB"] = SingleDriver(SelfComm(), open_source(path), memory_budget=int(float(b) * 2**20))
    for d in drivers.values():
        d.frame(scene)  # warm-up: macrocells, the cache's first fill
    times = {k: [] for k in drivers}
    cpu = {k: [] for k in drivers}
    reads = {k: [] for k in drivers}
    read_s = {k: [] for k in drivers}
    samples = {}
    for _ in range(args.reps):
        for k, d in drivers.items():
            ooc = d.pyramid.ooc
            before = ooc.cache.stats["read_seconds"] if ooc else 0.0
            t, c = time.perf_counter(), time.process_time()
            img = d.frame(scene)
            times[k].append(time.perf_counter() - t)
            cpu[k].append(time.process_time() - c)
            samples[k] = img.stats["samples"]
            reads[k].append(len(ooc.cache.frame_reads) if ooc else 0)
            read_s[k].append(ooc.cache.stats["read_seconds"] - before if ooc else 0.0)
    base = statistics.median(times["in-core"]) / samples["in-core"]
    base_cpu = statistics.median(cpu["in-core"]) / samples["in-core"]
    rows = []
    print(f"volume {args.size}^3 uint16 ({args.size ** 3 * 2 / 2**20:.0f} MiB), zstd 64^3 chunks; "
          f"in-core read {load_s:.1f} s; image {args.image}^2")
    print(f"{'run':<10} {'frame ms':>9} {'ns/sample':>10} {'vs in-core':>10} {'CPU ns/sample':>14} "
          f"{'vs in-core':>10} {'bricks read':>12} {'read s':>7}")
    for k in drivers:
        med = statistics.median(times[k])
        per = med / samples[k]
        per_cpu = statistics.median(cpu[k]) / samples[k]
        row = {"run": k, "frame_s": med, "s_per_sample": per, "ratio": per / base, "cpu_s_per_sample": per_cpu,
               "cpu_ratio": per_cpu / base_cpu, "cpu_times": cpu[k],
               "bricks_read": statistics.median(reads[k]), "read_s": statistics.median(read_s[k]),
               "samples": samples[k], "times": times[k]}
        rows.append(row)
        print(f"{k:<10} {med * 1e3:9.1f} {per * 1e9:10.2f} {per / base:10.2f} {per_cpu * 1e9:14.2f} "
              f"{per_cpu / base_cpu:10.2f} {row['bricks_read']:12.0f} {row['read_s']:7.2f}")
    for d in drivers.values():
        d.close()
    with open(os.path.join(args.out, "outofcore.json"), "w") as fh:
        json.dump({"size": args.size, "image": args.image, "load_s": load_s, "rows": rows}, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())

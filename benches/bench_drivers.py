"""Benchmarks of the frame pipeline (issue 11).

``compare``: the frame times of ``diaphane bench`` with this build and with an
earlier build (another virtual environment, e.g. the commit before the drivers),
interleaved A B B A over several rounds on the same scenes; prints each scene's
median time for both and their ratio (this build / the earlier one).

    python benches/bench_drivers.py compare --other /path/to/old/.venv/bin/diaphane --rounds 4

``inflight``: sort-last frames in flight — an orbit of the Marschner–Lobb scene
rendered one frame at a time (``in_flight=1``) and with frame k+1 rendering
while frame k composites (``in_flight=2``), interleaved, frames per second.
Run it under ``mpiexec`` (or ``--ranks N`` threads):

    mpiexec -n 3 python benches/bench_drivers.py inflight --frames 24 --size 512
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def _bench_once(exe: str, scene: str, size: int, reps: int, volume: int) -> float:
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "b.json")
        subprocess.run([exe, "bench", "--scenes", scene, "--sizes", f"{size}x{size}", "--reps", str(reps),
                        "--volume-size", str(volume), "--json", out], check=True, capture_output=True, text=True)
        with open(out) as fh:
            return json.load(fh)["records"][0]["median_s"]


def compare(args) -> dict:
    this = os.path.join(os.path.dirname(sys.executable), "diaphane")
    rows = []
    for scene in args.scenes.split(","):
        mine, theirs = [], []
        for r in range(args.rounds):
            order = (this, args.other) if r % 2 == 0 else (args.other, this)
            for exe in order:
                t = _bench_once(exe, scene, args.size, args.reps, args.volume_size)
                (mine if exe == this else theirs).append(t)
        a, b = statistics.median(mine), statistics.median(theirs)
        rows.append({"scene": scene, "size": args.size, "this_ms": a * 1e3, "other_ms": b * 1e3, "ratio": a / b,
                     "this_all_ms": [x * 1e3 for x in mine], "other_all_ms": [x * 1e3 for x in theirs]})
        print(f"{scene:<16} {args.size}²  this {a * 1e3:7.1f} ms   earlier {b * 1e3:7.1f} ms   ratio {a / b:.3f}",
              flush=True)
    return {"kind": "compare", "rows": rows}


def inflight(comm, args) -> dict | None:
    import diaphane
    from diaphane.bench import ml_bands_tf, ml_camera
    from diaphane.drivers import SortLastDriver
    vol = diaphane.datasets.marschner_lobb(args.volume_size)
    tf = ml_bands_tf()
    cams = [ml_camera().orbit(360.0 * i / args.frames, 0.0) for i in range(args.frames)]
    scenes = [diaphane.Scene(c, tf, args.size, args.size, shading=args.shading) for c in cams]
    times: dict[int, list] = {1: [], 2: []}
    drivers = {k: SortLastDriver(comm, vol, in_flight=k, strategy=args.strategy) for k in (1, 2)}
    for k in (1, 2):
        drivers[k].frames(scenes[:2])  # warm-up: macrocells, buffers
    for r in range(args.rounds):
        for k in ((1, 2) if r % 2 == 0 else (2, 1)):
            comm.barrier()
            t0 = time.perf_counter()
            drivers[k].frames(scenes)
            comm.barrier()
            times[k].append(time.perf_counter() - t0)
    for d in drivers.values():
        d.close()
    if comm.rank != 0:
        return None
    out = {"kind": "inflight", "ranks": comm.size, "frames": args.frames, "size": args.size,
           "shading": args.shading, "strategy": args.strategy}
    for k in (1, 2):
        med = statistics.median(times[k])
        out[f"in_flight_{k}"] = {"seconds": times[k], "fps": args.frames / med}
    out["speedup"] = out["in_flight_2"]["fps"] / out["in_flight_1"]["fps"]
    print(f"sort-last, {comm.size} ranks, {args.frames} frames of {args.size}² "
          f"({'shaded' if args.shading else 'unshaded'}): one at a time {out['in_flight_1']['fps']:.2f} fps, "
          f"two in flight {out['in_flight_2']['fps']:.2f} fps (x{out['speedup']:.2f})", flush=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="what", required=True)
    c = sub.add_parser("compare")
    c.add_argument("--other", required=True, help="the earlier build's diaphane executable")
    c.add_argument("--scenes", default="ml-composite,ml-shaded,ml-mip,ct-shaded")
    c.add_argument("--size", type=int, default=512)
    c.add_argument("--reps", type=int, default=5)
    c.add_argument("--rounds", type=int, default=4)
    c.add_argument("--volume-size", type=int, default=256)
    i = sub.add_parser("inflight")
    i.add_argument("--frames", type=int, default=24)
    i.add_argument("--size", type=int, default=512)
    i.add_argument("--rounds", type=int, default=3)
    i.add_argument("--volume-size", type=int, default=256)
    i.add_argument("--shading", action="store_true")
    i.add_argument("--strategy", default="auto")
    i.add_argument("--ranks", type=int, default=1, help="without mpiexec: in-process ranks")
    for p in (c, i):
        p.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.what == "compare":
        res = compare(args)
    else:
        from diaphane.transport import run_threads, world
        comm = world()
        res = run_threads(args.ranks, inflight, args)[0] if comm.size == 1 and args.ranks > 1 else inflight(comm,
                                                                                                           args)
    if res is not None and args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())

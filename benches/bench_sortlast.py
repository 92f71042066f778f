"""Sort-last benchmark: composite time per strategy at 512² and 1024² for N = 2
and 4 ranks under mpiexec, and end-to-end frame time against the single-process
renderer, on Marschner–Lobb (the VTK comparison's scene).

    .venv/bin/python benches/bench_sortlast.py --ranks 2,4 --sizes 512,1024 --reps 5 --out bench-results/sortlast

Every rank renders with one thread (RAYON_NUM_THREADS=1); the single-process
reference uses as many threads as the machine has cores.  On a 2-core machine
N = 4 oversubscribes the cores two to one, and N = 2 already uses both: the
timings say what the schedules cost here, not what a cluster would see.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.dirname(sys.executable)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ranks", default="2,4")
    ap.add_argument("--sizes", default="512,1024")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--volume-size", type=int, default=256)
    ap.add_argument("--out", default=os.path.join(ROOT, "bench-results", "sortlast"))
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    sizes = ",".join(f"{s}x{s}" for s in args.sizes.split(","))
    single = os.path.join(args.out, "single.json")
    subprocess.run([os.path.join(BIN, "diaphane"), "bench", "--scenes", "ml-composite", "--sizes", sizes,
                    "--reps", str(args.reps), "--volume-size", str(args.volume_size), "--json", single], check=True)
    results = {"single": json.load(open(single))["records"], "parallel": {}}
    for n in args.ranks.split(","):
        out = os.path.join(args.out, f"sortlast-{n}.json")
        env = dict(os.environ, RAYON_NUM_THREADS="1")
        subprocess.run([os.path.join(BIN, "mpiexec"), "-n", n, os.path.join(BIN, "diaphane"), "bench",
                        "--parallel", "sort-last", "--sizes", sizes, "--reps", str(args.reps), "--volume-size",
                        str(args.volume_size), "--json", out, "--plot", os.path.join(args.out, f"gantt-{n}.svg")],
                       check=True, env=env)
        results["parallel"][n] = json.load(open(out))["rows"]
    lines = ["| N | size | strategy | composite ms | (exchange | gather) | frame ms | single-process frame ms |",
             "|---|---|---|---|---|---|---|---|"]
    single_ms = {(r["width"], r["height"]): r["median_s"] * 1e3 for r in results["single"]}
    for n, rows in results["parallel"].items():
        for r in rows:
            lines.append(f"| {n} | {r['width']}² | {r['strategy']} | {r['composite_s'] * 1e3:.1f} | "
                         f"{r['exchange_s'] * 1e3:.1f} | {r['gather_s'] * 1e3:.1f} | {r['frame_s'] * 1e3:.1f} | "
                         f"{single_ms[(r['width'], r['height'])]:.1f} |")
    table = "\n".join(lines)
    print(table)
    with open(os.path.join(args.out, "table.md"), "w") as fh:
        fh.write(table + "\n")
    with open(os.path.join(args.out, "results.json"), "w") as fh:
        json.dump(results, fh, indent=1, default=lambda o: None)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Sort-first benchmark in the structure of the classic study: frame rate,
speedup, efficiency and response time for N = 1, 2, 3, 4 and each scheme, on
Marschner–Lobb 256³ at 512² (a 24-frame orbit), plus one heterogeneous run
(one worker slowed 3×) and one with 20 ms of latency per message.

    .venv/bin/python benches/bench_sortfirst.py --out bench-results/sortfirst

N = 1 renders in one process; N >= 2 runs under mpiexec with rank 0 as the
console and N − 1 workers, one render thread each (RAYON_NUM_THREADS=1).  On a
2-core machine N = 3 fills both cores with workers and N = 4 oversubscribes them.
The latency run uses in-process ranks (``--ranks``, ``--latency``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.dirname(sys.executable)
sys.path.insert(0, os.path.join(ROOT, "python"))


def run(cmd, out, env=None):
    subprocess.run(cmd + ["--json", out], check=True, env=env)
    return json.load(open(out))["rows"]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(ROOT, "bench-results", "sortfirst"))
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--size", default="512x512")
    ap.add_argument("--volume-size", type=int, default=256)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    base = [os.path.join(BIN, "diaphane"), "bench", "--parallel", "sort-first", "--sizes", args.size, "--frames",
            str(args.frames), "--volume-size", str(args.volume_size), "--threads", "1"]
    env = dict(os.environ, RAYON_NUM_THREADS="1")
    rows = run(base + ["--ranks", "1"], os.path.join(args.out, "n1.json"), env)
    for n in (2, 3, 4):
        rows += run([os.path.join(BIN, "mpiexec"), "-n", str(n)] + base, os.path.join(args.out, f"n{n}.json"), env)
    hetero = run([os.path.join(BIN, "mpiexec"), "-n", "4"] + base + ["--slow", "2:3", "--schemes", "pipelined"],
                 os.path.join(args.out, "hetero.json"), env)
    latency = run(base + ["--ranks", "3", "--latency", "0.02"], os.path.join(args.out, "latency.json"), env)
    from diaphane.bench import _with_speedup, sort_first_curves
    with open(os.path.join(args.out, "curves.svg"), "w") as fh:
        fh.write(sort_first_curves(rows))
    full = _with_speedup(rows)
    ones = [r["fps"] for r in rows if r["ranks"] == 1]
    one = sum(ones) / len(ones)

    def line(r, note=""):
        sh = " ".join(f"{k}:{v:.2f}" for k, v in r["shares"].items())
        idle = r.get("idle_s", {})
        idl = " ".join(f"{k}:{v:.2f}" for k, v in idle.items()) if idle else "—"
        sp = r["fps"] / one
        return (f"| {r['scheme']} | {r['ranks']} | {r['workers']} | {r['fps']:.2f} | {sp:.2f} | "
                f"{sp / r['workers']:.2f} | {r['response_s'] * 1e3:.0f} | {sh} | {idl} |{note}")

    head = ("| scheme | N | workers | frames/s | speedup | efficiency | response ms | share of the image per worker "
            "| worker idle s |\n|---|---|---|---|---|---|---|---|---|")
    text = ["### Ranks and schemes", head] + [line(r) for r in full]
    text += ["", "### Heterogeneous: worker rank 2 slowed 3× (pipelined, strips balanced)", head]
    text += [line(r) for r in hetero]
    text += ["", "### 20 ms per message (in-process ranks, N = 3)", head] + [line(r) for r in latency]
    table = "\n".join(text)
    print(table)
    with open(os.path.join(args.out, "table.md"), "w") as fh:
        fh.write(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

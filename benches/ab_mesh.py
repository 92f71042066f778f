"""Interleaved A/B of two builds of the cell projector.

Each build is a copy of the ``diaphane`` package directory (with its compiled
``_native`` module) under its own parent directory; rounds alternate the
builds in fresh processes, one thread, and report the minimum CPU time of the
process over a few frames per view, the frame's set-up (``setup_seconds``)
beside it, and the largest pixel difference from the first build (0.0: the
same image bit for bit).  CPU time drifts far less than wall time on a shared
machine.

    python benches/ab_mesh.py MESH.vtu /tmp/buildA /tmp/buildB --rounds 4
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

import numpy as np

CHILD = r'''
import sys, time
import numpy as np, diaphane
sys.path.insert(0, sys.argv[3])
from bench_mesh import transfer_function
mesh = diaphane.open_mesh(sys.argv[1])
tf = transfer_function(); u = mesh.median_edge_length
px = int(sys.argv[4]); frames = int(sys.argv[5])
out = []
for az in (30, 120):
    cam = diaphane.Camera.fit(mesh, az, 20)
    diaphane.render(mesh, cam, tf, px, px, unit_distance=u, threads=1)
    ts, ss = [], []
    for _ in range(frames):
        t0 = time.process_time()
        im = diaphane.render(mesh, cam, tf, px, px, unit_distance=u, threads=1)
        ts.append(time.process_time() - t0)
        ss.append(im.stats["setup_seconds"])
    out += [min(ts), min(ss)]
np.save(sys.argv[2], im.rgba)
print(" ".join(f"{t * 1e3:.1f}" for t in out))
'''


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mesh")
    ap.add_argument("builds", nargs="+", help="directories that each hold a diaphane package")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--pixels", type=int, default=512)
    a = ap.parse_args()
    for b in a.builds:
        if not os.path.isdir(os.path.join(b, "diaphane")):
            ap.error(f"{b} holds no diaphane package directory")
    here = os.path.dirname(os.path.abspath(__file__))
    res: dict[str, list[list[float]]] = {b: [] for b in a.builds}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(a.rounds):
            for i, b in enumerate(a.builds):
                env = dict(os.environ, PYTHONPATH=os.path.abspath(b), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
                o = subprocess.run([sys.executable, "-c", CHILD, a.mesh, os.path.join(tmp, f"{i}.npy"), here,
                                    str(a.pixels), str(a.frames)], env=env, capture_output=True, text=True)
                if o.returncode:
                    print(o.stderr, file=sys.stderr)
                    return 1
                res[b].append([float(x) for x in o.stdout.split()])
                print(f"round {r}  {b}: cpu/setup ms (az 30, az 120) {o.stdout.strip()}", flush=True)
        base = np.load(os.path.join(tmp, "0.npy"))
        for i, b in enumerate(a.builds):
            m = np.array(res[b]).min(0)
            diff = np.abs(np.load(os.path.join(tmp, f"{i}.npy")) - base).max()
            print(f"{b}: min cpu {m[0]:.1f} / {m[2]:.1f} ms, set-up {m[1]:.1f} / {m[3]:.1f} ms, max diff {diff}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

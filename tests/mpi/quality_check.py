"""Run under mpiexec: jittered (and pre-integrated) frames equal the single-process render.

    mpiexec -n N python tests/mpi/quality_check.py MODE [--jitter] [--preintegrated]

``MODE`` is ``sort-last`` (every strategy, the cameras of test_sortlast.py,
tolerance 1e-5) or ``sort-first`` (every scheme and work division, exact).
Rank 0 prints one line per case ending in ``ok`` or ``MISMATCH``; exit status 1
on a mismatch.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

import diaphane  # noqa: E402
from diaphane.composite import STRATEGIES  # noqa: E402
from diaphane.drivers import sortfirst as sf  # noqa: E402
from diaphane.parallel.comm import MPIComm, guarded  # noqa: E402
from diaphane.parallel.sortlast import SortLastRenderer  # noqa: E402

import test_sortfirst  # noqa: E402
from test_sortlast import cameras, make_volume, tf_for  # noqa: E402


def sort_last(comm, settings) -> int:
    vol = make_volume()
    tf = tf_for(vol)
    renderer = SortLastRenderer(comm, vol)
    bad = 0
    for name in STRATEGIES:
        for cname, cam in cameras(vol).items():
            img = renderer.render(cam, tf, 37, 29, strategy=name, early_termination=None, **settings)
            if comm.rank == 0:
                ref = diaphane.render(vol, cam, tf, 37, 29, early_termination=None, **settings)
                err = float(np.abs(img.rgba - ref.rgba).max())
                ok = err <= 1e-5
                bad += not ok
                print(f"sort-last {name} {cname} N={comm.size} max|diff|={err:.2e} {'ok' if ok else 'MISMATCH'}",
                      flush=True)
    return bad


def sort_first(comm, settings) -> int:
    vol, tf, cams = test_sortfirst.scene()
    jobs = [diaphane.Scene(c, tf, 61, 47, **settings) for c in cams]
    bad = 0
    for scheme in sf.SCHEMES:
        for mode in sf.MODES:
            out = sf.render_sort_first(comm, vol, jobs, scheme=scheme, mode=mode, tile=(16, 12))
            if comm.rank == 0:
                ok = len(out) == len(jobs) and all(
                    np.array_equal(img.rgba, diaphane.render(vol, j.camera, tf, 61, 47, **settings).rgba)
                    for img, j in zip(out, jobs))
                bad += not ok
                print(f"sort-first {scheme} {mode} N={comm.size} {'ok' if ok else 'MISMATCH'}", flush=True)
            comm.barrier()
    return bad


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=("sort-last", "sort-first"))
    ap.add_argument("--jitter", action="store_true")
    ap.add_argument("--preintegrated", action="store_true")
    args = ap.parse_args()
    comm = MPIComm()
    settings = {"jitter": args.jitter, "preintegrated": args.preintegrated}
    bad = (sort_last if args.mode == "sort-last" else sort_first)(comm, settings)
    return 1 if bad else 0


if __name__ == "__main__":
    comm = MPIComm()
    sys.exit(guarded(comm, main))

"""Run under mpiexec: sort-first frames equal the single-process render exactly.

    mpiexec -n N python tests/mpi/sortfirst_check.py [--kill RANK]

Rank 0 prints one line per (scheme, mode); exit status 1 on a mismatch.
``--kill RANK`` makes that worker kill itself after a few subtasks.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

import diaphane  # noqa: E402
from diaphane.drivers import sortfirst as sf  # noqa: E402
from diaphane.parallel.comm import MPIComm, guarded  # noqa: E402

from test_sortfirst import scene  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kill", type=int)
    args = ap.parse_args()
    comm = MPIComm()
    vol, tf, cams = scene()
    jobs = [diaphane.Scene(c, tf, 61, 47) for c in cams]
    bad = 0
    for scheme in sf.SCHEMES:
        for mode in sf.MODES:
            if args.kill is not None and comm.rank == args.kill and scheme == "preassign":
                os.kill(os.getpid(), signal.SIGKILL)
            out = sf.render_sort_first(comm, vol, jobs, scheme=scheme, mode=mode, tile=(16, 12))
            if comm.rank == 0:
                ok = len(out) == len(jobs) and all(
                    np.array_equal(img.rgba, diaphane.render(vol, j.camera, tf, 61, 47).rgba)
                    for img, j in zip(out, jobs))
                bad += not ok
                print(f"{scheme} {mode} N={comm.size} {'ok' if ok else 'MISMATCH'}", flush=True)
            comm.barrier()
    return 1 if bad else 0


if __name__ == "__main__":
    comm = MPIComm()
    sys.exit(guarded(comm, main))

"""Run under mpiexec: sort-last with every strategy equals the single-process render.

    mpiexec -n N python tests/mpi/sortlast_check.py [--fail raise|kill RANK] [--disagree RANK]

Exit status 0 when every frame matches (rank 0 prints one line per case), 1 on
a mismatch. ``--fail`` makes one rank raise or kill itself mid-run (failure tests).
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
from diaphane.parallel.comm import MPIComm, guarded  # noqa: E402
from diaphane.composite import STRATEGIES  # noqa: E402
from diaphane.parallel.sortlast import SortLastRenderer  # noqa: E402

from test_sortlast import cameras, make_volume, tf_for  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--fail", nargs=2, metavar=("MODE", "RANK"))
    ap.add_argument("--disagree", type=int)
    args = ap.parse_args()
    comm = MPIComm()
    vol = make_volume()
    tf = tf_for(vol)
    cams = cameras(vol)
    renderer = SortLastRenderer(comm, vol)
    bad = 0
    for name in STRATEGIES:
        for cname, cam in cams.items():
            if args.disagree is not None and comm.rank == args.disagree:
                cam = cam.orbit(1.0, 0)
            for method in ("composite", "mip"):
                if args.fail and int(args.fail[1]) == comm.rank and name == "radix-k":
                    if args.fail[0] == "kill":
                        os.kill(os.getpid(), signal.SIGKILL)
                    raise RuntimeError("injected failure")
                img = renderer.render(cam, tf, 37, 29, strategy=name, method=method, early_termination=None)
                if comm.rank == 0:
                    ref = diaphane.render(vol, cam, tf, 37, 29, method=method, early_termination=None)
                    err = float(np.abs(img.rgba - ref.rgba).max())
                    ok = err <= 1e-5
                    bad += not ok
                    print(f"{name} {cname} {method} N={comm.size} max|diff|={err:.2e} {'ok' if ok else 'MISMATCH'}",
                          flush=True)
    return 1 if bad else 0


if __name__ == "__main__":
    comm = MPIComm()
    sys.exit(guarded(comm, main))

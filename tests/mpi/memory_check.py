"""Run under mpiexec: each rank's added peak memory when rendering its brick of a
volume stored as .npy (printed by rank 0 as one line per rank, in MiB).

    mpiexec -n 4 python tests/mpi/memory_check.py VOLUME.npy
"""

from __future__ import annotations

import resource
import sys


def rss_mib() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> int:
    import diaphane
    from diaphane.io import open_source
    from diaphane.parallel.comm import MPIComm, guarded
    from diaphane.parallel.sortlast import SortLastRenderer

    comm = MPIComm()

    def run():
        before = rss_mib()
        src = open_source(sys.argv[1])
        r = SortLastRenderer(comm, src)
        cam = diaphane.Camera.fit(type("D", (), {"bounds": ((0, 0, 0), tuple(n - 1 for n in src.dims))})(), 30, 20)
        tf = diaphane.TransferFunction.preset("bone", r.value_range(), "high", 0.3)
        r.render(cam, tf, 512, 512, shading=True, strategy="radix-k")
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        rows = comm.allgather((comm.rank, peak - before, src.nbytes / 2**20))
        if comm.rank == 0:
            for rank, added, total in rows:
                print(f"rank {rank} added {added:.1f} MiB of a {total:.0f} MiB volume", flush=True)
        return 0

    return guarded(comm, run)


if __name__ == "__main__":
    sys.exit(main())

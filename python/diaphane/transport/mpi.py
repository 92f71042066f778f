"""MPI through mpi4py: the production transport under ``mpiexec``."""

from __future__ import annotations

import time
from typing import Any, Sequence

import numpy as np

from .._optional import require
from .comm import Counters


class _MPIRequest:
    def __init__(self, req: Any, nbytes: int | None, comm: "MPIComm") -> None:
        self.req, self.nbytes, self.comm = req, nbytes, comm

    def wait(self) -> int:
        MPI = require("mpi4py.MPI")
        st = MPI.Status()
        t0 = time.perf_counter()
        self.req.Wait(st)
        self.comm.counters.wait_seconds += time.perf_counter() - t0
        return self.nbytes if self.nbytes is not None else st.Get_count(MPI.BYTE)


class MPIComm:
    """MPI through mpi4py; pixels travel as raw byte buffers, never pickled."""

    def __init__(self, comm: Any = None) -> None:
        MPI = require("mpi4py.MPI")
        self.MPI = MPI
        self.comm = comm if comm is not None else MPI.COMM_WORLD
        self.rank = self.comm.Get_rank()
        self.size = self.comm.Get_size()
        self.counters = Counters()

    def isend(self, buf: np.ndarray, dest: int, tag: int) -> _MPIRequest:
        b = np.ascontiguousarray(buf).view(np.uint8).reshape(-1)
        self.counters.bytes_sent += b.nbytes
        self.counters.messages_sent += 1
        r = _MPIRequest(self.comm.Isend([b, self.MPI.BYTE], dest=dest, tag=tag), b.nbytes, self)
        r.buf = b  # keep the buffer alive until the send completes
        return r

    def irecv(self, buf: np.ndarray, source: int, tag: int) -> _MPIRequest:
        b = buf.view(np.uint8).reshape(-1)
        return _MPIRequest(self.comm.Irecv([b, self.MPI.BYTE], source=source, tag=tag), None, self)

    def waitany(self, requests: Sequence[_MPIRequest], timeout: float | None = None) -> tuple[int, int] | None:
        st = self.MPI.Status()
        t0 = time.perf_counter()
        reqs = [r.req for r in requests]
        if timeout is None:
            i = self.MPI.Request.Waitany(reqs, st)
        else:
            deadline = time.monotonic() + timeout
            while True:
                i, flag = self.MPI.Request.Testany(reqs, st)
                if flag:
                    break
                if time.monotonic() > deadline:
                    self.counters.wait_seconds += time.perf_counter() - t0
                    return None
                time.sleep(0.0005)
        self.counters.wait_seconds += time.perf_counter() - t0
        r = requests[i]
        n = r.nbytes if r.nbytes is not None else st.Get_count(self.MPI.BYTE)
        if r.nbytes is None:
            self.counters.bytes_recv += n
            self.counters.messages_recv += 1
        return i, n

    def waitall(self, requests: Sequence[_MPIRequest]) -> None:
        t0 = time.perf_counter()
        sts = [self.MPI.Status() for _ in requests]
        self.MPI.Request.Waitall([r.req for r in requests], sts)
        self.counters.wait_seconds += time.perf_counter() - t0
        for r, st in zip(requests, sts):
            if r.nbytes is None:
                self.counters.bytes_recv += st.Get_count(self.MPI.BYTE)
                self.counters.messages_recv += 1

    def allgather(self, obj: Any) -> list:
        return self.comm.allgather(obj)

    def bcast(self, obj: Any, root: int = 0) -> Any:
        return self.comm.bcast(obj, root=root)

    def barrier(self) -> None:
        self.comm.Barrier()

    def split(self, color: int, key: int | None = None) -> "MPIComm":
        c = MPIComm(self.comm.Split(color, self.rank if key is None else key))
        c.world_rank = getattr(self, "world_rank", self.rank)
        return c

    def abort(self, message: str) -> None:
        import sys
        sys.stderr.write(f"diaphane: error: rank {self.rank}: {message}\n")
        sys.stderr.flush()
        # give the launcher a moment to forward the line before the job is torn down
        time.sleep(0.3)
        self.comm.Abort(2)  # the command line's exit status for an error



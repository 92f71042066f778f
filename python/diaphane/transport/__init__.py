"""How ranks talk: the :class:`~.comm.Comm` protocol and its implementations
(MPI, threads of one process, a single rank), and the wire format of partial
images (:mod:`.wire`)."""

from __future__ import annotations

from .comm import Comm, Counters, Request, SelfComm, guarded, launched_under_mpi, world
from .threads import ThreadComm, run_threads


def __getattr__(name: str):
    # MPIComm imports mpi4py only when asked for
    if name == "MPIComm":
        from .mpi import MPIComm
        return MPIComm
    raise AttributeError(name)


__all__ = ["Comm", "Counters", "MPIComm", "Request", "SelfComm", "ThreadComm", "guarded", "launched_under_mpi",
           "run_threads", "world"]

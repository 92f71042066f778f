"""Communicators: the small protocol every parallel schedule is written against.

Implementations (IceT's transport table, in Python):

* :class:`~.mpi.MPIComm`: MPI through mpi4py, buffer-based for pixels (``Isend`` /
  ``Irecv`` of uint8 numpy buffers; only small metadata is pickled, in the
  collectives), the production transport under ``mpiexec``;
* :class:`~.threads.ThreadComm`: N ranks as threads of one process, for tests and for
  simulating schedules at large N; it counts bytes and messages exactly;
* :class:`SelfComm`: one rank, no launcher.

All count ``bytes_sent``, ``bytes_recv``, ``messages_sent`` and the seconds
spent blocked in waits.  A failure on one rank ends every rank's waits with a
:class:`~diaphane.errors.ParallelError` naming the rank and the cause.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from .._optional import require
from ..errors import DiaphaneError, ParallelError


@dataclass
class Counters:
    bytes_sent: int = 0
    bytes_recv: int = 0
    messages_sent: int = 0
    messages_recv: int = 0
    wait_seconds: float = 0.0

    def snapshot(self) -> dict:
        return dataclasses.asdict(self)


class Request(Protocol):
    def wait(self) -> int:
        """Complete; returns the number of bytes transferred."""


class Comm(Protocol):
    rank: int
    size: int
    counters: Counters

    def isend(self, buf: np.ndarray, dest: int, tag: int) -> Request: ...
    def irecv(self, buf: np.ndarray, source: int, tag: int) -> Request: ...
    def waitany(self, requests: Sequence[Request], timeout: float | None = None) -> tuple[int, int] | None: ...
    def waitall(self, requests: Sequence[Request]) -> None: ...
    def allgather(self, obj: Any) -> list: ...
    def bcast(self, obj: Any, root: int = 0) -> Any: ...
    def barrier(self) -> None: ...
    def abort(self, message: str) -> None: ...


class SelfComm:
    """One rank, no launcher: collectives are identities, nothing is sent."""

    rank = 0
    size = 1

    def __init__(self) -> None:
        self.counters = Counters()

    def isend(self, buf, dest, tag):  # pragma: no cover - a 1-rank schedule sends nothing
        raise ParallelError("a single rank has nobody to send to")

    irecv = isend

    def waitany(self, requests):  # pragma: no cover
        raise ParallelError("a single rank waits for nobody")

    def waitall(self, requests) -> None:
        if requests:  # pragma: no cover
            raise ParallelError("a single rank waits for nobody")

    def allgather(self, obj):
        return [obj]

    def bcast(self, obj, root=0):
        return obj

    def barrier(self) -> None:
        pass

    def split(self, color: int, key: int | None = None) -> "SelfComm":
        return self

    def abort(self, message: str) -> None:
        # one process: nobody else to name it to
        raise ParallelError(message)


def guarded(comm: Comm, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """Run ``fn`` on this rank; on an exception, end the whole run with one line
    naming this rank and the cause (MPI: ``Abort``, so no rank is left waiting)."""
    try:
        return fn(*args, **kwargs)
    except KeyboardInterrupt:
        if comm.size > 1:
            comm.abort("interrupted")
        raise
    except Exception as exc:  # noqa: BLE001 - every failure ends the run, named
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        comm.abort(msg if isinstance(exc, DiaphaneError) else f"{type(exc).__name__}: {msg}")
        raise


def launched_under_mpi() -> bool:
    """True when this process was started by an MPI launcher with more than one rank."""
    import os
    keys = ("PMI_SIZE", "PMIX_RANK", "OMPI_COMM_WORLD_SIZE", "MPI_LOCALNRANKS", "PMI_RANK")
    if not any(k in os.environ for k in keys):
        return False
    try:
        MPI = require("mpi4py.MPI")
    except ImportError:
        return False
    return MPI.COMM_WORLD.Get_size() > 1


def world() -> Comm:
    """The communicator of this run: MPI's world under a launcher, else a single rank."""
    if launched_under_mpi():
        from .mpi import MPIComm
        return MPIComm()
    return SelfComm()


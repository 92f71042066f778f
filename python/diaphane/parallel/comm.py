"""Communicators: the small protocol every parallel schedule is written against.

Two implementations:

* :class:`MPIComm`: MPI through mpi4py, buffer-based for pixels (``Isend`` /
  ``Irecv`` of uint8 numpy buffers; only small metadata is pickled, in the
  collectives), the production transport under ``mpiexec``;
* :class:`ThreadComm`: N ranks as threads of one process, for tests and for
  simulating schedules at large N; it counts bytes and messages exactly.

Both count ``bytes_sent``, ``bytes_recv``, ``messages_sent`` and the seconds
spent blocked in waits.  A failure on one rank ends every rank's waits with a
:class:`~diaphane.errors.ParallelError` naming the rank and the cause.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections import defaultdict, deque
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


# -- in-process ranks ------------------------------------------------------------

class _World:
    """Shared state of N thread ranks: mailboxes, collectives and the failure flag."""

    def __init__(self, size: int, timeout: float, latency: float = 0.0, parent: "_World | None" = None) -> None:
        self.parent = parent
        self.subworlds: dict[tuple[int, Any], "_World"] = {}
        self.size = size
        self.timeout = timeout
        #: seconds a message takes to arrive (stands in for a real network)
        self.latency = latency
        self.cond = threading.Condition()
        # one condition per rank on the same lock: a message wakes its receiver only
        self.conds = [threading.Condition(self.cond) for _ in range(size)]
        self.boxes: dict[tuple[int, int, int], deque] = defaultdict(deque)
        self.arrived: list[deque] = [deque() for _ in range(size)]
        self.in_transit: list = []
        self.seq = 0
        self.courier: threading.Thread | None = None
        self.courier_wake = threading.Condition(self.cond)
        self.failed: tuple[int, str] | None = None
        self.gen: dict[str, int] = defaultdict(int)
        self.slots: dict[tuple[str, int], dict[int, Any]] = defaultdict(dict)

    def check(self) -> None:
        if self.failed is None and self.parent is not None and self.parent.failed is not None:
            self.failed = self.parent.failed
        if self.failed is not None:
            rank, msg = self.failed
            raise ParallelError(f"rank {rank} failed: {msg}")

    def post(self, key: tuple[int, int, int], data: bytes) -> None:
        """Deliver a message (call with the lock held)."""
        self.boxes[key].append(data)
        self.arrived[key[1]].append(key)
        self.conds[key[1]].notify_all()

    def delay(self, key: tuple[int, int, int], data: bytes) -> None:
        """Deliver after ``latency`` seconds, in sending order, from one courier thread."""
        import heapq
        with self.cond:
            self.seq += 1
            heapq.heappush(self.in_transit, (time.monotonic() + self.latency, self.seq, key, data))
            if self.courier is None:
                self.courier = threading.Thread(target=self._courier, name="courier", daemon=True)
                self.courier.start()
            self.courier_wake.notify()

    def _courier(self) -> None:
        import heapq
        with self.cond:
            while True:
                if not self.in_transit:
                    self.courier_wake.wait(0.5)
                    continue
                due = self.in_transit[0][0]
                now = time.monotonic()
                if due > now:
                    self.courier_wake.wait(due - now)
                    continue
                _, _, key, data = heapq.heappop(self.in_transit)
                self.post(key, data)

    def notify_everyone(self) -> None:
        for c in self.conds:
            c.notify_all()

    def wait_for(self, ready: Callable[[], bool], what: str, rank: int) -> None:
        deadline = time.monotonic() + self.timeout
        while not ready():
            self.check()
            left = deadline - time.monotonic()
            if left <= 0:
                self.failed = self.failed or (rank, f"timed out after {self.timeout:g} s waiting for {what}")
                self.notify_everyone()
                self.check()
            self.conds[rank].wait(min(left, 0.25))
        self.check()


class _Done:
    def __init__(self, n: int) -> None:
        self.n = n

    def wait(self) -> int:
        return self.n


class _ThreadRecv:
    def __init__(self, comm: "ThreadComm", buf: np.ndarray, source: int, tag: int) -> None:
        self.comm, self.buf, self.key = comm, buf, (source, comm.rank, tag)
        self.n: int | None = None

    def _fill(self, data: bytes) -> None:
        if len(data) > self.buf.nbytes:
            raise ParallelError(f"rank {self.comm.rank}: message of {len(data)} bytes from rank "
                                f"{self.key[0]} does not fit a {self.buf.nbytes}-byte buffer")
        self.buf.view(np.uint8).reshape(-1)[:len(data)] = np.frombuffer(data, np.uint8)
        self.n = len(data)
        c = self.comm.counters
        c.bytes_recv += self.n
        c.messages_recv += 1

    def wait(self) -> int:
        self.comm.waitall([self])
        return self.n  # type: ignore[return-value]


class ThreadComm:
    """One rank of an in-process world (see :func:`run_threads`).

    Messages go to per-(source, destination, tag) mailboxes; the receiver is
    told which mailbox got a message, so matching costs O(1) per message even
    with hundreds of ranks.
    """

    def __init__(self, world: _World, rank: int) -> None:
        self.world = world
        self.rank = rank
        self.size = world.size
        self.counters = Counters()
        self._posted: dict[tuple[int, int, int], deque] = defaultdict(deque)
        self._done: list[_ThreadRecv] = []

    def isend(self, buf: np.ndarray, dest: int, tag: int) -> _Done:
        data = np.ascontiguousarray(buf).view(np.uint8).reshape(-1).tobytes()
        key = (self.rank, dest, tag)
        w = self.world
        with w.cond:
            w.check()
            self.counters.bytes_sent += len(data)
            self.counters.messages_sent += 1
        if w.latency > 0:
            w.delay(key, data)
        else:
            with w.cond:
                w.post(key, data)
        return _Done(len(data))

    def irecv(self, buf: np.ndarray, source: int, tag: int) -> _ThreadRecv:
        r = _ThreadRecv(self, buf, source, tag)
        with self.world.cond:
            box = self.world.boxes.get(r.key)
            if box:
                r._fill(box.popleft())
                self._done.append(r)
            else:
                self._posted[r.key].append(r)
        return r

    def _deliver(self) -> None:
        """Match arrived messages to posted receives (call with the world's lock held)."""
        arrived = self.world.arrived[self.rank]
        while arrived:
            key = arrived.popleft()
            posted = self._posted.get(key)
            if posted:
                r = posted.popleft()
                r._fill(self.world.boxes[key].popleft())
                self._done.append(r)

    def waitany(self, requests: Sequence[Any], timeout: float | None = None) -> tuple[int, int] | None:
        """Complete one request; ``(index, bytes)``, or None after ``timeout`` seconds."""
        for i, r in enumerate(requests):
            if isinstance(r, _Done):
                return i, r.n
        t0 = time.perf_counter()
        index = {id(r): i for i, r in enumerate(requests)}
        found: list[tuple[int, int]] = []

        def ready() -> bool:
            self._deliver()
            for j, r in enumerate(self._done):
                i = index.get(id(r))
                if i is not None:
                    del self._done[j]
                    found.append((i, r.n))
                    return True
            return False

        with self.world.cond:
            if timeout is None:
                self.world.wait_for(ready, "a message", self.rank)
            else:
                deadline = time.monotonic() + timeout
                while not ready():
                    self.world.check()
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self.world.conds[self.rank].wait(min(left, 0.25))
        self.counters.wait_seconds += time.perf_counter() - t0
        return found[0] if found else None

    def waitall(self, requests: Sequence[Any]) -> None:
        t0 = time.perf_counter()
        recvs = [r for r in requests if isinstance(r, _ThreadRecv)]

        def ready() -> bool:
            self._deliver()
            return all(r.n is not None for r in recvs)

        with self.world.cond:
            self.world.wait_for(ready, "messages", self.rank)
            done = {id(r) for r in recvs}
            self._done = [r for r in self._done if id(r) not in done]
        self.counters.wait_seconds += time.perf_counter() - t0

    def _collective(self, kind: str, value: Any) -> dict[int, Any]:
        w = self.world
        with w.cond:
            w.check()
            g = w.gen[(kind, self.rank)]
            w.gen[(kind, self.rank)] = g + 1
            slot = w.slots[(kind, g)]
            slot[self.rank] = value
            if len(slot) == w.size:
                w.notify_everyone()
            w.wait_for(lambda: len(slot) == w.size, f"the other ranks in {kind}", self.rank)
            return dict(slot)

    def allgather(self, obj: Any) -> list:
        slot = self._collective("allgather", obj)
        return [slot[r] for r in range(self.size)]

    def bcast(self, obj: Any, root: int = 0) -> Any:
        return self._collective("bcast", obj)[root]

    def barrier(self) -> None:
        self._collective("barrier", None)

    def split(self, color: int, key: int | None = None) -> "ThreadComm":
        """Sub-communicators of the ranks with the same ``color`` (ordered by ``key``)."""
        key = self.rank if key is None else key
        everyone = self.allgather((color, key))
        members = sorted((r for r in range(self.size) if everyone[r][0] == color),
                         key=lambda r: (everyone[r][1], r))
        w = self.world
        with w.cond:
            self._splits = getattr(self, "_splits", 0) + 1
            sid = (self._splits, color)
            if sid not in w.subworlds:
                w.subworlds[sid] = _World(len(members), w.timeout, w.latency, parent=w)
            sub = w.subworlds[sid]
        c = ThreadComm(sub, members.index(self.rank))
        c.world_rank = getattr(self, "world_rank", self.rank)
        return c

    def abort(self, message: str) -> None:
        w = self.world
        with w.cond:
            w.failed = w.failed or (self.rank, message)
            w.notify_everyone()
        top = w.parent
        while top is not None:
            with top.cond:
                top.failed = top.failed or (getattr(self, "world_rank", self.rank), message)
                top.notify_everyone()
            top = top.parent


def run_threads(size: int, fn: Callable[..., Any], *args: Any, timeout: float = 120.0, latency: float = 0.0,
                **kwargs: Any) -> list:
    """Run ``fn(comm, *args, **kwargs)`` on ``size`` thread ranks; returns their results.

    ``latency`` delays every message by that many seconds (a stand-in network).

    If a rank raises, the others are released from their waits and a
    :class:`ParallelError` naming the first failing rank and its cause is raised.
    """
    if int(size) < 1:
        raise ParallelError(f"need at least one rank, got {size}")
    world = _World(int(size), timeout, latency)
    results: list[Any] = [None] * world.size
    errors: dict[int, BaseException] = {}

    def body(rank: int) -> None:
        comm = ThreadComm(world, rank)
        try:
            results[rank] = fn(comm, *args, **kwargs)
        except BaseException as exc:  # noqa: BLE001 - reported below with the rank
            errors[rank] = exc
            if not isinstance(exc, ParallelError) or world.failed is None:
                comm.abort(f"{type(exc).__name__}: {exc}")

    threads = [threading.Thread(target=body, args=(r,), name=f"rank-{r}", daemon=True) for r in range(world.size)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        rank, msg = world.failed if world.failed else (min(errors), str(errors[min(errors)]))
        first = errors.get(rank) or errors[min(errors)]
        raise ParallelError(f"rank {rank} failed: {msg}") from first
    return results


# -- MPI -------------------------------------------------------------------------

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
        self.comm.Abort(1)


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
        raise ParallelError(f"rank 0 failed: {message}")


def guarded(comm: Comm, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """Run ``fn`` on this rank; on an exception, end the whole run with one line
    naming this rank and the cause (MPI: ``Abort``, so no rank is left waiting)."""
    try:
        return fn(*args, **kwargs)
    except KeyboardInterrupt:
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
    return MPIComm() if launched_under_mpi() else SelfComm()


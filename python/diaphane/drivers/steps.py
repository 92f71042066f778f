"""This rank's voxels of each time step, read ahead of their use within a memory
budget (the I/O-hiding half of the time-varying pipeline).

A :class:`StepData` reads one box of the grid (a brick and its ghost layers,
or the whole grid) of any time step of a source.  ``plan(steps)`` says which
steps come next, in order; a reader thread loads them while the current one
renders, reserving each step's bytes in the :class:`Budget` before it reads,
so the budget is never exceeded.  ``get(t)`` returns a step's array (waiting
for it if it is not there yet) and keeps it until ``release(t)``; a loaded step
that is no longer planned is dropped.  A step of an in-memory volume is a view,
never read or counted.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable, Sequence

import numpy as np

from ..errors import ParallelError, SceneError


class Budget:
    """Tracked allocations of step data; ``acquire`` blocks until the bytes fit, so
    the budget is never exceeded (a request larger than the whole budget is an
    error, named)."""

    def __init__(self, nbytes: int) -> None:
        self.limit = int(nbytes)
        self.used = 0
        self.peak = 0
        self.cond = threading.Condition()

    def check(self, n: int) -> None:
        if n > self.limit:
            raise SceneError(f"one step's data ({n} bytes) exceeds the memory budget of {self.limit} bytes")

    def acquire(self, n: int, give_up: Callable[[], bool]) -> bool:
        self.check(n)
        with self.cond:
            while self.used + n > self.limit:
                if give_up():
                    return False
                self.cond.wait(0.05)
            self.used += n
            self.peak = max(self.peak, self.used)
            return True

    def release(self, n: int) -> None:
        with self.cond:
            self.used -= n
            self.cond.notify_all()


class StepData:
    """One box of every time step of ``source``, for this rank.

    Parameters
    ----------
    source : a :class:`~diaphane.Volume` (one step, in memory) or a source with
        ``read_brick(box, t)`` and ``n_steps`` (a file, a series)
    box : ``((x0, x1), (y0, y1), (z0, z1))`` or None (the whole grid)
    budget : bytes of step data this rank may hold at once
    prefetch : read planned steps ahead on a thread (False: read each when asked)
    read_delay : ``read_delay(t)`` seconds added to every read (a slow file
        system, for tests and experiments)
    """

    def __init__(self, source: Any, box=None, *, budget: int = 1 << 30, prefetch: bool = True,
                 read_delay: Callable[[int], float] | None = None) -> None:
        self.source = source
        self.box = None if box is None else tuple((int(a), int(b)) for a, b in box)
        # a Volume (or a mesh) is the data itself; sources read it
        self.in_memory = not hasattr(source, "read_brick")
        self.n_steps = 1 if self.in_memory else int(source.n_steps)
        self.budget = Budget(budget)
        self.read_delay = read_delay
        if self.in_memory:
            self.nbytes = 0
        elif hasattr(source, "step_nbytes"):  # steps that are objects (meshes), read whole
            self.nbytes = int(source.step_nbytes)
        else:
            dims = tuple(source.dims) if self.box is None else tuple(b - a for a, b in self.box)
            self.nbytes = int(np.prod(dims)) * np.dtype(source.dtype).itemsize
        self.loaded: dict[int, np.ndarray] = {}
        self.pinned: dict[int, int] = {}
        self.read_seconds: dict[int, float] = {}
        #: (seconds the last held step's read took, seconds waited for it)
        self.last_read = (0.0, 0.0)
        self.planned: list[int] = []
        self.cond = threading.Condition()
        self.current: tuple[int, Any] | None = None
        self.stopping = False
        self.error: BaseException | None = None
        self.thread: threading.Thread | None = None
        if prefetch and not self.in_memory:
            self.thread = threading.Thread(target=self._reader, name="prefetch", daemon=True)
            self.thread.start()

    # -- what the drivers call --------------------------------------------------------
    def plan(self, steps: Sequence[int]) -> None:
        """The steps this rank will ask for next, in order (replaces the previous
        plan; loaded steps that are neither planned nor in use are dropped)."""
        if self.in_memory:
            return
        want = [int(t) % self.n_steps for t in steps]
        with self.cond:
            self.planned = list(dict.fromkeys(want))
            for t in [t for t in self.loaded if t not in self.planned and not self.pinned.get(t)]:
                self._drop(t)
            self.cond.notify_all()

    def get(self, t: int) -> tuple[Any, float, float]:
        """Step ``t``'s array (a :class:`Volume` for an in-memory source), the
        seconds its read took and the seconds waited for it here."""
        if self.in_memory:
            return self.source, 0.0, 0.0
        t0 = time.perf_counter()
        with self.cond:
            if t not in self.loaded:
                if t in self.planned:
                    self.planned.remove(t)
                self.planned.insert(0, t)
                self._make_room()
                self.cond.notify_all()
            while t not in self.loaded:
                if self.error is not None:
                    raise self.error
                if self.thread is None:
                    self.cond.release()
                    try:
                        self._load(t)
                    finally:
                        self.cond.acquire()
                    continue
                self.cond.wait(0.05)
                # a later step the reader loaded meanwhile (the plan changed under it) must not
                # keep the budget from the step asked for now
                self._make_room()
            self.pinned[t] = self.pinned.get(t, 0) + 1
            if t in self.planned:
                self.planned.remove(t)
            return self.loaded[t], self.read_seconds.get(t, 0.0), time.perf_counter() - t0

    def hold(self, t: int, wrap: Callable[[Any, int], Any]) -> Any:
        """Step ``t`` as ``wrap(array, t)`` makes it (a Volume, a Brick: what keeps its
        macrocell grid), kept as the current step until another is asked for; the
        previous current step goes back to the budget (first, when the budget
        holds only one step)."""
        if self.current is not None and self.current[0] == t:
            if self.current[1] is None:  # adopted: wrap it now
                self.current = (t, wrap(self.loaded[t], t))
            return self.current[1]
        if self.current is not None and not self.room_for(t):
            self.release(self.current[0])
            self.current = None
        arr, secs, waited = self.get(t)
        self.last_read = (secs, waited)
        obj = wrap(arr, t)
        if self.current is not None:
            self.release(self.current[0])
        self.current = (t, obj)
        return obj

    def adopt(self, t: int, arr: np.ndarray) -> None:
        """Take ``arr`` as step ``t``'s data (already assembled: a moved brick) and
        make it the current step."""
        if self.in_memory:
            return
        if arr.nbytes != self.nbytes:
            raise ParallelError(f"step {t}: {arr.nbytes} bytes adopted for a box of {self.nbytes}")
        self.budget.acquire(self.nbytes, lambda: self.stopping)
        with self.cond:
            self.loaded[t] = arr
            self.read_seconds[t] = 0.0
        self.get(t)
        self.current = (t, None)

    def room_for(self, t: int) -> bool:
        """Whether step ``t`` can be had without giving back a step in use."""
        with self.cond:
            return self.in_memory or t in self.loaded or self.budget.used + self.nbytes <= self.budget.limit

    def release(self, t: int) -> None:
        """Done with step ``t`` (its memory goes back to the budget unless it is planned again)."""
        if self.in_memory:
            return
        with self.cond:
            n = self.pinned.get(t, 0) - 1
            if n > 0:
                self.pinned[t] = n
                return
            self.pinned.pop(t, None)
            if t in self.loaded and t not in self.planned:
                self._drop(t)

    def close(self) -> None:
        with self.cond:
            self.stopping = True
            self.cond.notify_all()
        if self.thread is not None:
            self.thread.join(timeout=5)
        with self.cond:
            for t in list(self.loaded):
                self._drop(t)

    @property
    def peak(self) -> int:
        return self.budget.peak

    # -- reading ----------------------------------------------------------------------
    def _make_room(self) -> None:
        """Drop loaded steps planned after the first one, latest first, until the
        first planned step fits (call with the lock held)."""
        later = [t for t in reversed(self.planned[1:]) if t in self.loaded and not self.pinned.get(t)]
        while later and self.budget.used + self.nbytes > self.budget.limit:
            self._drop(later.pop(0))

    def _drop(self, t: int) -> None:
        del self.loaded[t]
        self.budget.release(self.nbytes)

    def _load(self, t: int) -> None:
        """Read step ``t`` within the budget (called without the lock held)."""
        if not self.budget.acquire(self.nbytes, lambda: self.stopping):
            return
        t0 = time.perf_counter()
        try:
            if self.read_delay is not None:
                time.sleep(self.read_delay(t))
            arr = self.source.read_brick(self.box, t)
            if isinstance(arr, np.ndarray) and arr.nbytes != self.nbytes:
                raise ParallelError(f"step {t} read {arr.nbytes} bytes, expected {self.nbytes}")
        except BaseException:
            self.budget.release(self.nbytes)
            raise
        with self.cond:
            self.read_seconds[t] = time.perf_counter() - t0
            self.loaded[t] = arr
            if t not in self.planned and not self.pinned.get(t):
                self._drop(t)  # the plan changed while it was read
            self.cond.notify_all()

    def _reader(self) -> None:
        try:
            while True:
                with self.cond:
                    while not self.stopping and not [t for t in self.planned if t not in self.loaded]:
                        self.cond.wait(0.1)
                    if self.stopping:
                        return
                    t = next(t for t in self.planned if t not in self.loaded)
                self.budget.check(self.nbytes)
                self._load(t)
        except BaseException as exc:  # noqa: BLE001 - re-raised in get()
            with self.cond:
                self.error = exc
                self.cond.notify_all()

"""Time-varying volumes rendered by groups of processors, with I/O hidden.

N ranks split into L groups (``comm.split``); group g renders the time steps
t ≡ g (mod L), each with sort-last (bricks) or sort-first (strips) inside the
group.  L = 1 is pure intra-volume parallelism, L = N pure inter-volume
parallelism.  The group's leader compresses each frame and sends it to rank 0,
which writes frames strictly in time order, holding at most ``reorder`` frames.

Inside every rank a prefetch thread reads the next steps' data while the
current step renders, up to a memory budget (bytes of prefetched data) that is
never exceeded; on the leaders a writer thread compresses the previous frame.
Every rank records per-step stage times; rank 0 records when each frame was
written, which gives the start-up latency, the overall time and the inter-frame
delays.
"""

from __future__ import annotations

import math
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from ..camera import Camera
from ..errors import ParallelError, SceneError
from ..image import Image
from ..transfer import TransferFunction
from ..volume import Volume, grow_box
from .decompose import KdTree

TAG_FRAME = 21
FRAME_PREFIX = 2  # int64: step, length


class Budget:
    """Tracked allocations of prefetched step data; ``acquire`` blocks until the
    bytes fit, so the budget is never exceeded (a request larger than the whole
    budget is an error, named)."""

    def __init__(self, nbytes: int) -> None:
        self.limit = int(nbytes)
        self.used = 0
        self.peak = 0
        self.cond = threading.Condition()

    def acquire(self, n: int, stop: threading.Event) -> bool:
        if n > self.limit:
            raise SceneError(f"one step's data ({n} bytes) exceeds the memory budget of {self.limit} bytes")
        with self.cond:
            while self.used + n > self.limit:
                if stop.is_set():
                    return False
                self.cond.wait(0.1)
            self.used += n
            self.peak = max(self.peak, self.used)
            return True

    def release(self, n: int) -> None:
        with self.cond:
            self.used -= n
            self.cond.notify_all()


class Prefetcher:
    """Reads ``steps`` in order on a thread, ahead of their use, within ``budget``."""

    def __init__(self, read: Callable[[int], np.ndarray], nbytes: int, steps: Sequence[int], budget: Budget,
                 delay: Callable[[int], float] | None = None) -> None:
        self.read, self.nbytes, self.steps, self.budget, self.delay = read, int(nbytes), list(steps), budget, delay
        self.ready: dict[int, tuple[np.ndarray, int, float]] = {}
        self.cond = threading.Condition()
        self.stop = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="prefetch", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            for t in self.steps:
                # the bytes are reserved before the read allocates them
                if not self.budget.acquire(self.nbytes, self.stop):
                    return
                t0 = time.perf_counter()
                if self.delay is not None:
                    time.sleep(self.delay(t))
                arr = self.read(t)
                secs = time.perf_counter() - t0
                if arr.nbytes != self.nbytes:
                    raise ParallelError(f"step {t} read {arr.nbytes} bytes, expected {self.nbytes}")
                with self.cond:
                    self.ready[t] = (arr, arr.nbytes, secs)
                    self.cond.notify_all()
        except BaseException as exc:  # noqa: BLE001 - re-raised in get()
            with self.cond:
                self.error = exc
                self.cond.notify_all()

    def get(self, t: int) -> tuple[np.ndarray, float, float]:
        """The data of step ``t``: (array, seconds spent reading it, seconds waited for it)."""
        t0 = time.perf_counter()
        with self.cond:
            while t not in self.ready:
                if self.error is not None:
                    raise self.error
                self.cond.wait(0.1)
            arr, n, secs = self.ready.pop(t)
        return arr, secs, time.perf_counter() - t0

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=5)


@dataclass
class SeriesResult:
    """What rank 0 returns: the frames' write times and every rank's records."""

    written: list[float] = field(default_factory=list)
    start: float = 0.0
    records: list[dict] = field(default_factory=list)
    groups: int = 1
    budget_peak: dict[int, int] = field(default_factory=dict)
    images: dict[int, np.ndarray] = field(default_factory=dict)

    @property
    def startup_latency(self) -> float:
        return self.written[0] - self.start if self.written else math.nan

    @property
    def overall(self) -> float:
        return self.written[-1] - self.start if self.written else math.nan

    @property
    def delays(self) -> list[float]:
        return list(np.diff(self.written)) if len(self.written) > 1 else []

    def summary(self) -> dict:
        d = self.delays
        return {"groups": self.groups, "frames": len(self.written), "startup_latency": self.startup_latency,
                "overall": self.overall, "mean_delay": float(np.mean(d)) if d else math.nan,
                "worst_delay": float(np.max(d)) if d else math.nan}


def _encode_frame(img: Image, background, fmt: str) -> bytes:
    if fmt == "png":
        return img.png_bytes(background, fast=True)
    return np.ascontiguousarray(img.to_uint8(background)).tobytes()


def render_series(comm, series, camera: Camera | Callable[[int], Camera], tf: TransferFunction, width: int,
                  height: int, *, groups: int = 1, parallel: str = "sort-last", steps: Sequence[int] | None = None,
                  budget: int = 1 << 30, reorder: int = 8, write: Callable[[int, bytes], Any] | None = None,
                  frame_format: str = "png", background=(0.0, 0.0, 0.0), read_delay: Callable[[int], float] | None
                  = None, keep_images: bool = False, prefetch: bool = True, threads: int | None = None,
                  **render_options: Any) -> SeriesResult | None:
    """Render the steps of ``series`` with ``groups`` processor groups.

    ``camera`` is a camera or a function of the step.  Rank 0 calls ``write(t,
    data)`` for every frame in time order (``data``: PNG bytes, or raw RGB8
    bytes with ``frame_format="rgb"``) and returns a :class:`SeriesResult`;
    other ranks return None.  ``budget`` bounds the bytes of prefetched data per
    rank; ``read_delay(t)`` adds seconds to each read (a stand-in for a slow
    file system, for tests); ``prefetch=False`` reads each step when it is needed.
    """
    n = comm.size
    L = int(groups)
    if not 1 <= L <= n:
        raise SceneError(f"groups must be between 1 and the number of ranks ({n}), got {groups}")
    if parallel not in ("sort-last", "sort-first"):
        raise SceneError(f"parallel must be sort-last or sort-first, got {parallel!r}")
    steps = list(range(series.n_steps) if steps is None else steps)
    g = comm.rank % L
    # group g: the ranks r with r % L == g, ordered by rank, so its leader is rank g
    group = comm.split(g, comm.rank)
    mine = [t for i, t in enumerate(steps) if i % L == g]
    cam_of = camera if callable(camera) else (lambda t, c=camera: c)
    tracked = Budget(budget)
    records: list[dict] = []
    # what this rank reads per step: its brick (sort-last) or the whole step (sort-first)
    stored = None
    if parallel == "sort-last":  # the box SortLastRenderer gives this rank
        tree = KdTree(series.dims, group.size, spacing=series.spacing)
        stored = grow_box(tree.leaves[group.rank], series.dims, shading=True)
    box = stored if stored is not None else tuple((0, d) for d in series.dims)
    nbytes = int(np.prod([hi - lo for lo, hi in box])) * np.dtype(series.dtype).itemsize

    def read(t):
        return series.read_brick(box, t)

    pre = Prefetcher(read, nbytes, mine, tracked, read_delay) if prefetch else None
    writer: queue.Queue | None = None
    sends: list = []
    result = SeriesResult(groups=L) if comm.rank == 0 else None
    comm.barrier()
    t_start = time.perf_counter()
    if result is not None:
        result.start = t_start
    wthread = None
    if group.rank == 0:
        writer = queue.Queue(maxsize=2)

        def compress_and_send():
            while True:
                item = writer.get()
                if item is None:
                    return
                t, img, rec = item
                t0 = time.perf_counter()
                data = _encode_frame(img, background, frame_format)
                rec["compress"] = time.perf_counter() - t0
                head = np.array([t, len(data)], np.int64).view(np.uint8)
                msg = np.concatenate([head, np.frombuffer(data, np.uint8)])
                if comm.rank == 0:
                    local_frames[t] = msg
                    with local_cond:
                        local_cond.notify_all()
                else:
                    sends.append(comm.isend(msg, 0, TAG_FRAME + t % 1024))

        local_frames: dict[int, np.ndarray] = {}
        local_cond = threading.Condition()
        wthread = threading.Thread(target=compress_and_send, name="compress", daemon=True)
        wthread.start()
    reader = None
    if comm.rank == 0:
        reader = threading.Thread(target=_collect, name="writer", daemon=True,
                                  args=(comm, steps, L, reorder, write, result, width, height, frame_format,
                                        local_frames if group.rank == 0 else None, local_cond, keep_images))
        reader.start()
    try:
        for t in mine:
            rec = {"step": t, "rank": comm.rank, "group": g}
            t0 = time.perf_counter()
            if pre is not None:
                arr, rsecs, waited = pre.get(t)
            else:
                tracked.acquire(nbytes, threading.Event())
                if read_delay is not None:
                    time.sleep(read_delay(t))
                arr = read(t)
                rsecs = waited = time.perf_counter() - t0
            rec["read"], rec["read_wait"] = rsecs, waited
            t1 = time.perf_counter()
            img = _render_step(group, parallel, arr, series, t, cam_of(t), tf, width, height, threads,
                               render_options)
            rec["render"] = time.perf_counter() - t1
            tracked.release(nbytes)
            del arr
            if writer is not None and img is not None:
                writer.put((t, img, rec))
            rec["total"] = time.perf_counter() - t0
            records.append(rec)
    finally:
        if pre is not None:
            pre.close()
        if writer is not None:
            writer.put(None)
            wthread.join()
    for s in sends:
        s.wait()
    if reader is not None:
        reader.join()
    everyone = comm.allgather((records, tracked.peak))
    if result is not None:
        for r, (recs, peak) in enumerate(everyone):
            result.records += recs
            result.budget_peak[r] = peak
        return result
    return None


def _render_step(group, parallel, arr, series, t, cam, tf, width, height, threads, opts):
    from ..render import render
    if parallel == "sort-last":
        from .sortlast import SortLastRenderer
        r = SortLastRenderer(group, series, t=t, brick=arr)
        return r.render(cam, tf, width, height, threads=threads, **opts)
    from . import sortfirst as sf
    vol = Volume(arr, series.spacing, series.origin)
    if group.size == 1:
        return render(vol, cam, tf, width, height, threads=threads, **_render_kwargs(opts))
    job = sf.Job(cam, tf, width, height, **_render_kwargs(opts))
    out = sf.render_sort_first(group, vol, [job], threads=threads)
    return out[0] if group.rank == 0 else None


def _render_kwargs(opts: dict) -> dict:
    keep = ("method", "step", "shading", "early_termination", "crop", "crop_space")
    return {k: v for k, v in opts.items() if k in keep}


def _collect(comm, steps, L, reorder, write, result, width, height, fmt, local_frames, local_cond, keep) -> None:
    """Rank 0: receive frames from the group leaders and write them in time order,
    holding at most ``reorder`` of them (receives are posted only that far ahead)."""
    maxlen = width * height * 4 + (1 << 20)
    pending: dict[int, tuple[Any, np.ndarray]] = {}
    bufs = [np.empty(maxlen, np.uint8) for _ in range(reorder)]
    free = list(range(reorder))
    nxt = 0

    def post(i):
        t = steps[i]
        leader = i % L
        if leader == 0:
            return
        b = free.pop()
        pending[i] = (comm.irecv(bufs[b], leader, TAG_FRAME + t % 1024), bufs[b], b)

    posted = 0
    while posted < len(steps) and posted < reorder and free:
        post(posted)
        posted += 1
    while nxt < len(steps):
        t = steps[nxt]
        if nxt % L == 0:
            with local_cond:
                while t not in local_frames:
                    local_cond.wait(0.1)
                msg = local_frames.pop(t)
        else:
            req, buf, b = pending.pop(nxt)
            nbytes = req.wait()
            msg = buf[:nbytes].copy()
            free.append(b)
        step, length = msg[:16].view(np.int64)
        if int(step) != t:
            raise ParallelError(f"rank 0 expected step {t}, received step {int(step)}")
        data = msg[16:16 + int(length)].tobytes()
        if write is not None:
            write(t, data)
        if keep:
            result.images[t] = data
        result.written.append(time.perf_counter())
        nxt += 1
        while posted < len(steps) and free and posted - nxt < reorder:
            post(posted)
            posted += 1


def choose_groups(comm, series, camera, tf, width, height, parallel="sort-last", **opts) -> dict:
    """``--groups auto``: a short probe on step 0, then L from a simple model.

    Probe: rank 0 reads the whole step (R seconds) and renders it alone (T1);
    then all N ranks render it as one group (TN, the group's strategy included).
    Model: the parallel efficiency of a group of s ranks falls linearly in its
    overhead from 1 at s = 1 to E_N = T1 / (N·TN) at s = N, so a step takes
    T(s) = T1 / (s·E(s)) to render; every rank reads its part, R/s (sort-first:
    the whole step, R); with reading overlapped a group spends
    P(s) = max(R/s, T(s)) per step.  With S steps and L = N/s groups:
    start-up latency ≈ R/s + T(s), inter-frame delay ≈ P(s)/L, overall ≈
    start-up + (⌈S/L⌉ − 1)·P(s).  L minimises the overall time (ties: the
    smaller start-up latency).
    """
    from ..render import render
    n = comm.size
    cam0 = camera(0) if callable(camera) else camera
    kw = _render_kwargs(opts)
    R = T1 = 0.0
    if comm.rank == 0:
        t0 = time.perf_counter()
        whole = series.read_brick(None, 0)
        R = time.perf_counter() - t0
        vol = Volume(whole, series.spacing, series.origin)
        render(vol, cam0, tf, 16, 16, **kw)  # macrocells, outside the timing
        t1 = time.perf_counter()
        render(vol, cam0, tf, width, height, **kw)
        T1 = time.perf_counter() - t1
        del whole, vol
    R, T1 = comm.bcast((R, T1), 0)
    TN = T1
    if n > 1:
        if parallel == "sort-last":
            from .sortlast import SortLastRenderer
            tree = KdTree(series.dims, n, spacing=series.spacing)
            stored = grow_box(tree.leaves[comm.rank], series.dims, True)
            r = SortLastRenderer(comm, series, brick=series.read_brick(stored, 0))
            r.render(cam0, tf, 16, 16, **opts)
            comm.barrier()
            t2 = time.perf_counter()
            r.render(cam0, tf, width, height, **opts)
        else:
            from . import sortfirst as sf
            vol = Volume(series.read_brick(None, 0), series.spacing, series.origin)
            comm.barrier()
            t2 = time.perf_counter()
            sf.render_sort_first(comm, vol, [sf.Job(cam0, tf, width, height, **kw)])
        TN = max(comm.allgather(time.perf_counter() - t2))
    eff_n = min(1.0, T1 / (n * TN)) if TN > 0 else 1.0
    S = series.n_steps
    cands = []
    for L in range(1, n + 1):
        if n % L:
            continue
        s = n // L
        eff = 1.0 / (1.0 + (1.0 / max(eff_n, 1e-6) - 1.0) * (s - 1) / max(1, n - 1))
        render_s = T1 / (s * eff)
        read_s = R / s if parallel == "sort-last" else R
        per = max(read_s, render_s)
        startup = read_s + render_s
        overall = startup + (math.ceil(S / L) - 1) * per
        cands.append({"groups": L, "group_size": s, "predicted_overall": overall, "predicted_startup": startup,
                      "predicted_delay": per / L, "efficiency": eff})
    best = min(cands, key=lambda c: (round(c["predicted_overall"], 6), c["predicted_startup"]))
    return {"choice": best["groups"], "probe_read_step": R, "probe_render_one_rank": T1,
            "probe_render_all_ranks": TN, "efficiency_all_ranks": eff_n, "candidates": cands}


def frames_writer(folder: str) -> Callable[[int, bytes], None]:
    """Write ``frame_00000.png``, ``frame_00001.png``, … into ``folder``."""
    os.makedirs(folder, exist_ok=True)

    def write(t: int, data: bytes) -> None:
        path = os.path.join(folder, f"frame_{t:05d}.png")
        tmp = path + ".part"
        with open(tmp, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)

    return write

"""Sort-first (image-parallel) rendering: a console hands out strips or tiles of
the image to workers that each hold the whole volume.

Rank 0 is the console: it announces each frame (camera, transfer function,
settings) to the workers, sends them subtasks — rectangles of the image — and
assembles what they return.  Workers render their rectangle with the
single-process renderer (so assembled frames equal it exactly) and send it back.

Assignment schemes (``SCHEMES``):

* ``simple``: a worker gets its next subtask when its previous result arrives;
* ``preassign``: every worker always has one more subtask queued, so it never
  waits on the network between subtasks;
* ``pipelined``: pre-assignment with ``frames_in_flight`` frames open at once
  (k image buffers): subtasks of the next frames go out before the current one
  is complete.  Frames are delivered complete and in order.

Work division (``mode``):

* ``strips``: one strip per worker per frame, cut by :class:`~.balance.Balancer`
  from a slowly forgetting estimate of each worker's speed;
* ``tiles``: many tiles per frame taken by whichever worker has room (dynamic,
  work-stealing-like balancing).

A worker that stops answering (``worker_timeout`` seconds with subtasks
pending) is declared dead and its subtasks go to the others; under MPI a
killed process ends the whole job (the launcher's doing), with its message.
"""

from __future__ import annotations

import pickle
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from ..camera import Camera
from ..errors import ParallelError, SceneError
from ..image import Image
from ..render import Partial, finish, method_info, render, render_partial
from ..transfer import TransferFunction
from ..volume import Volume
from .balance import DEFAULT_ALPHA, Balancer, equal_strips, row_costs
from .blend import blend_into, empty_partial
from .compositing.execute import HEADER_INTS, Scratch, decode, encode, max_message_bytes

TAG_CONTROL, TAG_RESULT = 11, 12
CONTROL_BYTES = 1 << 20
PREFIX = 4  # float64: frame, task, seconds, samples

SCHEMES = {
    "simple": {"depth": 1, "pipelined": False},
    "preassign": {"depth": 2, "pipelined": False},
    "pipelined": {"depth": 2, "pipelined": True},
}
MODES = ("strips", "tiles")


@dataclass
class Job:
    """One frame to render."""

    camera: Camera
    tf: TransferFunction
    width: int
    height: int
    method: str = "composite"
    step: float = 0.5
    shading: Any = False
    early_termination: Any = 0.99
    crop: Any = None
    crop_space: str = "world"

    def to_dict(self) -> dict:
        sh = self.shading.to_dict() if hasattr(self.shading, "to_dict") else self.shading
        return {"camera": self.camera.to_dict(), "tf": self.tf.to_dict(), "width": int(self.width),
                "height": int(self.height), "method": method_info(self.method)["name"], "step": float(self.step),
                "shading": sh, "early_termination": self.early_termination, "crop": self.crop,
                "crop_space": self.crop_space}

    @classmethod
    def from_dict(cls, d: dict) -> "Job":
        d = dict(d)
        d["camera"] = Camera.from_dict(d["camera"])
        d["tf"] = TransferFunction.from_dict(d["tf"])
        return cls(**d)

    def render_kwargs(self) -> dict:
        return dict(step=self.step, method=self.method, shading=self.shading,
                    early_termination=self.early_termination, crop=self.crop, crop_space=self.crop_space)


def _control(comm, dest: int, msg: dict) -> Any:
    data = np.frombuffer(pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL), np.uint8)
    if data.nbytes > CONTROL_BYTES:
        raise SceneError(f"control message of {data.nbytes} bytes exceeds {CONTROL_BYTES}")
    return comm.isend(data, dest, TAG_CONTROL)


# -- worker ------------------------------------------------------------------------

def worker(comm, volume: Volume, *, slowdown: float = 1.0, threads: int | None = None,
           tile: Sequence[int] | None = None, die_after: int | None = None,
           sleep_per_sample: float | None = None, renderer: str = "cpu") -> dict:
    """Serve the console until it says stop; returns this worker's statistics.

    Test hooks standing in for unequal machines: ``slowdown`` > 1 sleeps
    ``(slowdown - 1)`` times each render's duration after it; with
    ``sleep_per_sample`` a subtask takes ``slowdown × (render + sleep_per_sample ×
    samples)`` (a cost model that dominates the real render, so that
    measurements on a small shared machine are not drowned by its noise).  ``die_after`` stops
    answering after that many subtasks (failure handling).
    """
    jobs: dict[int, Job] = {}
    buf = np.empty(CONTROL_BYTES, np.uint8)
    scratch = Scratch()
    sends: deque = deque()
    stats = {"rank": comm.rank, "tasks": 0, "busy": 0.0, "idle": 0.0, "samples": 0}
    while True:
        t0 = time.perf_counter()
        n = comm.irecv(buf, 0, TAG_CONTROL).wait()
        stats["idle"] += time.perf_counter() - t0
        msg = pickle.loads(buf[:n].tobytes())
        op = msg["op"]
        if op == "frame":
            jobs[msg["id"]] = Job.from_dict(msg["job"])
            for old in [f for f in jobs if f < msg["id"] - 64]:
                del jobs[old]
        elif op == "task":
            if die_after is not None and stats["tasks"] >= die_after:
                # stop answering, as a hung or lost worker would (test hook)
                stats["died"] = True
                return stats
            job = jobs[msg["frame"]]
            t1 = time.perf_counter()
            part = render_partial(volume, job.camera, job.tf, job.width, job.height, rect=msg["rect"],
                                  threads=threads, tile=tile, renderer=renderer, **job.render_kwargs())
            secs = time.perf_counter() - t1
            samples = int(part.stats["samples"])
            if sleep_per_sample:
                # the subtask costs slowdown × (render + sleep_per_sample per sample)
                time.sleep((slowdown - 1.0) * secs + slowdown * sleep_per_sample * samples)
                secs = time.perf_counter() - t1
            elif slowdown > 1.0:
                time.sleep((slowdown - 1.0) * secs)
                secs = time.perf_counter() - t1
            stats["tasks"] += 1
            stats["busy"] += secs
            stats["samples"] += samples
            while len(sends) >= 2:
                sends.popleft().wait()
            slot = stats["tasks"] % 2
            rect = tuple(part.rect)
            out = scratch.get(("result", slot), PREFIX * 8 + max_message_bytes(rect, part.kind))
            out[:PREFIX * 8].view(np.float64)[:] = (msg["frame"], msg["task"], secs, samples)
            encode(part, rect, (msg["frame"], msg["task"]), out[PREFIX * 8:])
            n_body = _encoded_size(out[PREFIX * 8:])
            sends.append(comm.isend(out[:PREFIX * 8 + n_body], 0, TAG_RESULT))
        elif op == "stop":
            for s in sends:
                s.wait()
            payload = np.frombuffer(pickle.dumps(stats), np.uint8)
            head = np.array([-1.0, -1.0, 0.0, 0.0], np.float64).view(np.uint8)
            comm.isend(np.concatenate([head, payload]), 0, TAG_RESULT).wait()
            return stats
        else:
            raise ParallelError(f"rank {comm.rank}: unknown control message {op!r}")


def _encoded_size(buf: np.ndarray) -> int:
    """Length of the piece encoded at the start of ``buf`` (from its header)."""
    hdr = buf[:HEADER_INTS * 4].view(np.int32)
    x0, y0, x1, y1 = (int(v) for v in hdr[3:7])
    npix = (x1 - x0) * (y1 - y0)
    color = hdr[1] == 0
    if hdr[2] == 0:
        return HEADER_INTS * 4 + npix * (16 if color else 8)
    nruns, nfull = int(hdr[9]), int(hdr[10])
    return HEADER_INTS * 4 + nruns * 4 + nfull * (16 if color else 8)


# -- console -----------------------------------------------------------------------

@dataclass
class _Frame:
    id: int
    job: Job
    image: Partial
    opened: float
    tasks: dict[int, tuple] = field(default_factory=dict)   # task -> rect
    done: set = field(default_factory=set)
    owner: dict[int, int] = field(default_factory=dict)     # task -> worker it went to
    work: dict[int, float] = field(default_factory=dict)    # worker -> samples
    secs: dict[int, float] = field(default_factory=dict)    # worker -> seconds
    pixels: dict[int, int] = field(default_factory=dict)    # worker -> pixels
    strips: list | None = None
    finished: float | None = None

    @property
    def complete(self) -> bool:
        return len(self.done) == len(self.tasks)


class Console:
    """Rank 0 of a sort-first run.

    Parameters
    ----------
    scheme : ``simple``, ``preassign`` or ``pipelined``
    frames_in_flight : image buffers of the pipelined scheme (k)
    mode : ``strips`` (balanced by the performance estimate) or ``tiles``
    tile : tile size in pixels for ``tiles``
    alpha : forgetting factor of the estimate (0.9 as in the classic study)
    balance : adapt the strips (False: static equal strips, for comparison)
    worker_timeout : seconds without an answer, with subtasks pending, after
        which a worker is declared dead and its subtasks go to the others
    """

    def __init__(self, comm, *, scheme: str = "pipelined", frames_in_flight: int = 2, mode: str = "strips",
                 tile: Sequence[int] = (64, 64), alpha: float = DEFAULT_ALPHA, balance: bool = True,
                 worker_timeout: float = 10.0) -> None:
        if scheme not in SCHEMES:
            raise SceneError(f"unknown sort-first scheme {scheme!r}; choose one of {', '.join(SCHEMES)}")
        if mode not in MODES:
            raise SceneError(f"unknown sort-first mode {mode!r}; choose one of {', '.join(MODES)}")
        if comm.rank != 0:
            raise ParallelError("the console is rank 0")
        self.comm = comm
        self.scheme = scheme
        self.depth = SCHEMES[scheme]["depth"]
        self.in_flight = max(1, int(frames_in_flight)) if SCHEMES[scheme]["pipelined"] else 1
        self.mode = mode
        self.tile = (int(tile[0]), int(tile[1]))
        self.balance = balance
        self.worker_timeout = float(worker_timeout)
        self.workers = list(range(1, comm.size))
        self.alive = set(self.workers)
        self.balancer = Balancer(max(1, len(self.workers)), alpha)
        self.index = {w: i for i, w in enumerate(self.workers)}
        self.records: list[dict] = []
        self.events: list[str] = []
        self.worker_stats: dict[int, dict] = {}
        self._row_cost: np.ndarray | None = None
        self.scratch = Scratch()

    # -- subtasks -------------------------------------------------------------------
    def _open(self, fid: int, job: Job, queues: dict, shared: deque) -> _Frame:
        w, h = int(job.width), int(job.height)
        fr = _Frame(fid, job, empty_partial(job.method, (w, h)), time.perf_counter())
        for wk in sorted(self.alive):
            _control(self.comm, wk, {"op": "frame", "id": fid, "job": job.to_dict()})
        if self.mode == "strips":
            if self.balance:
                cost = self._row_cost if self._row_cost is not None and self._row_cost.size == h else None
                strips = self.balancer.cut(h, cost)
            else:
                strips = equal_strips(h, len(self.workers))
            fr.strips = strips
            for i, (y0, y1) in enumerate(strips):
                if y1 <= y0:
                    continue
                wk = self.workers[i]
                t = len(fr.tasks)
                fr.tasks[t] = (0, y0, w, y1)
                target = wk if wk in self.alive else self._fastest_alive()
                queues[target].append((fid, t))
        else:
            tw, th = self.tile
            for y0 in range(0, h, th):
                for x0 in range(0, w, tw):
                    t = len(fr.tasks)
                    fr.tasks[t] = (x0, y0, min(x0 + tw, w), min(y0 + th, h))
                    shared.append((fid, t))
        return fr

    def _fastest_alive(self) -> int:
        return max(self.alive, key=lambda wk: self.balancer.p[self.index[wk]])

    def run(self, jobs: Iterable[Job], on_frame: Callable[[int, Image], Any] | None = None) -> list[Image]:
        """Render the frames; returns them in order (also passed to ``on_frame`` as they complete)."""
        jobs = list(jobs)
        comm = self.comm
        if not self.workers:
            raise ParallelError("a sort-first console needs at least one worker")
        queues: dict[int, deque] = {wk: deque() for wk in self.workers}
        shared: deque = deque()
        outstanding: dict[int, list] = {wk: [] for wk in self.workers}
        last_heard = {wk: time.perf_counter() for wk in self.workers}
        frames: dict[int, _Frame] = {}
        out: list[Image] = []
        next_open = next_deliver = 0
        max_bytes = max(PREFIX * 8 + max_message_bytes((0, 0, int(j.width), int(j.height)), "color")
                        for j in jobs) if jobs else 1
        bufs = {wk: self.scratch.get(("res", wk), max_bytes) for wk in self.workers}
        reqs = {wk: comm.irecv(bufs[wk], wk, TAG_RESULT) for wk in self.workers}
        t_start = time.perf_counter()
        while next_deliver < len(jobs):
            while next_open < len(jobs) and len(frames) < self.in_flight:
                frames[next_open] = self._open(next_open, jobs[next_open], queues, shared)
                next_open += 1
            for wk in sorted(self.alive):
                while len(outstanding[wk]) < self.depth:
                    q = queues[wk] if self.mode == "strips" else shared
                    if not q:
                        break
                    fid, t = q.popleft()
                    fr = frames[fid]
                    if t in fr.done:
                        continue
                    fr.owner[t] = wk
                    _control(comm, wk, {"op": "task", "frame": fid, "task": t, "rect": fr.tasks[t]})
                    if not outstanding[wk]:
                        last_heard[wk] = time.perf_counter()
                    outstanding[wk].append((fid, t))
            live = sorted(self.alive)
            got = comm.waitany([reqs[wk] for wk in live], timeout=0.5)
            now = time.perf_counter()
            if got is None:
                for wk in live:
                    if outstanding[wk] and now - last_heard[wk] > self.worker_timeout:
                        self._declare_dead(wk, outstanding, queues, shared, frames)
                if not self.alive:
                    raise ParallelError("every sort-first worker stopped answering")
                continue
            j, nbytes = got
            wk = live[j]
            last_heard[wk] = now
            data = bufs[wk][:nbytes]
            fid, t, secs, samples = data[:PREFIX * 8].view(np.float64)
            fid, t = int(fid), int(t)
            if (fid, t) in outstanding[wk]:
                outstanding[wk].remove((fid, t))
            fr = frames.get(fid)
            if fr is None or t in fr.done:
                # a late answer for a subtask done elsewhere
                reqs[wk] = comm.irecv(bufs[wk], wk, TAG_RESULT)
                continue
            piece, _ = decode(data[PREFIX * 8:], fr.job.method, fr.image.size, self.scratch, ("dec", wk))
            blend_into(fr.image, piece, src_in_front=True)
            # the buffer is free again only now: post the next receive into it
            reqs[wk] = comm.irecv(bufs[wk], wk, TAG_RESULT)
            fr.done.add(t)
            fr.work[wk] = fr.work.get(wk, 0.0) + samples
            fr.secs[wk] = fr.secs.get(wk, 0.0) + secs
            r = fr.tasks[t]
            fr.pixels[wk] = fr.pixels.get(wk, 0) + (r[2] - r[0]) * (r[3] - r[1])
            if fr.complete:
                fr.finished = now
                self._learn(fr)
            while next_deliver in frames and frames[next_deliver].complete:
                fr = frames.pop(next_deliver)
                img = finish(fr.image, fr.job.tf)
                self._record(fr, t_start)
                img.stats["sort_first"] = self.records[-1]
                out.append(img)
                if on_frame is not None:
                    on_frame(fr.id, img)
                next_deliver += 1
        self._stop(reqs, bufs)
        return out

    def _declare_dead(self, wk, outstanding, queues, shared, frames) -> None:
        self.alive.discard(wk)
        lost = outstanding.pop(wk, [])
        outstanding[wk] = []
        self.events.append(f"worker rank {wk} did not answer for {self.worker_timeout:g} s with "
                           f"{len(lost)} subtask(s) pending: declared dead, its subtasks reassigned")
        if not self.alive:
            raise ParallelError(f"worker rank {wk} stopped answering and no worker is left")
        for fid, t in lost + list(queues.get(wk, [])):
            if self.mode == "strips":
                queues[self._fastest_alive()].appendleft((fid, t))
            else:
                shared.appendleft((fid, t))
        queues[wk] = deque()

    def _learn(self, fr: _Frame) -> None:
        if self.mode != "strips" or not self.balance:
            return
        work = [fr.work.get(wk, 0.0) for wk in self.workers]
        secs = [fr.secs.get(wk, 0.0) for wk in self.workers]
        self.balancer.update(work, secs)
        if fr.strips is not None:
            samples_per_strip = [fr.work.get(wk, 0.0) for wk in self.workers]
            self._row_cost = row_costs(fr.job.height, fr.strips, samples_per_strip)

    def _record(self, fr: _Frame, t_start: float) -> None:
        total_px = fr.job.width * fr.job.height
        total_work = sum(fr.work.values()) or 1.0
        self.records.append({
            "frame": fr.id, "opened": fr.opened - t_start, "finished": fr.finished - t_start,
            "delivered": time.perf_counter() - t_start, "response": fr.finished - fr.opened,
            "share_pixels": {wk: fr.pixels.get(wk, 0) / total_px for wk in self.workers},
            "share_work": {wk: fr.work.get(wk, 0.0) / total_work for wk in self.workers},
            "seconds": {wk: fr.secs.get(wk, 0.0) for wk in self.workers},
            "estimate": {wk: float(self.balancer.p[self.index[wk]]) for wk in self.workers},
            "tasks": len(fr.tasks),
        })

    def _stop(self, reqs, bufs) -> None:
        comm = self.comm
        for wk in sorted(self.alive):
            _control(comm, wk, {"op": "stop"})
        pending = sorted(self.alive)
        deadline = time.perf_counter() + max(self.worker_timeout, 5.0)
        while pending and time.perf_counter() < deadline:
            got = comm.waitany([reqs[wk] for wk in pending], timeout=0.5)
            if got is None:
                continue
            j, nbytes = got
            wk = pending[j]
            data = bufs[wk][:nbytes]
            if data[:8].view(np.float64)[0] == -1.0:
                self.worker_stats[wk] = pickle.loads(data[PREFIX * 8:].tobytes())
                pending.pop(j)
            else:
                reqs[wk] = comm.irecv(bufs[wk], wk, TAG_RESULT)


def render_sort_first(comm, volume: Volume, jobs: Iterable[Job], *, slow: dict[int, float] | None = None,
                      threads: int | None = None, render_tile: Sequence[int] | None = None,
                      die_after: dict[int, int] | None = None, sleep_per_sample: float | None = None,
                      renderer: str | dict[int, str] = "cpu", **console_options) -> list[Image] | dict:
    """Every rank calls this: rank 0 runs the console and returns the frames in
    order; workers serve and return their statistics.  With one rank, the frames
    are rendered locally.  ``console_options`` go to :class:`Console` (``tile``
    is the subtask size there); ``render_tile`` is the renderer's task shape."""
    jobs = list(jobs)
    mine = renderer.get(comm.rank, "cpu") if isinstance(renderer, dict) else renderer
    if comm.size == 1:
        return [render(volume, j.camera, j.tf, j.width, j.height, threads=threads, tile=render_tile,
                       renderer=mine, **j.render_kwargs()) for j in jobs]
    if comm.rank == 0:
        console = Console(comm, **console_options)
        images = console.run(jobs)
        render_sort_first.last_console = console  # type: ignore[attr-defined]
        return images
    return worker(comm, volume, slowdown=(slow or {}).get(comm.rank, 1.0), threads=threads, tile=render_tile,
                  die_after=(die_after or {}).get(comm.rank), sleep_per_sample=sleep_per_sample, renderer=mine)


def orbit(camera: Camera, frames: int, degrees: float = 360.0) -> list[Camera]:
    """``frames`` cameras turning ``degrees`` about the view-up axis."""
    return [camera.orbit(degrees * i / frames, 0.0) for i in range(frames)]

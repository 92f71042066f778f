"""The sort-first console: rank 0 hands out subtasks (rectangles of the image)
to the workers and assembles what they return.

Assignment schemes (``SCHEMES``):

* ``simple``: a worker gets its next subtask when its previous result arrives;
* ``preassign``: every worker always has one more subtask queued, so it never
  waits on the network between subtasks;
* ``pipelined``: pre-assignment with ``frames_in_flight`` frames open at once
  (k image buffers): subtasks of the next frames go out before the current one
  is complete.  Frames are delivered complete and in order.

Work division (``MODES``):

* ``strips``: one strip per worker per frame, cut by :class:`~diaphane.decompose.balance.Balancer`
  from a slowly forgetting estimate of each worker's speed;
* ``tiles``: many tiles per frame taken by whichever worker has room (dynamic,
  work-stealing-like balancing).

The console lives as long as its driver: the balancer's estimate, the cost
per row of the last frame and the buffers carry over from frame to frame (and
from one call to the next, e.g. across the frames of an interactive session).

When the run encodes its frames (a viewer, ``animate``), each worker
compresses the strip or tile it rendered and the console collects the pieces
as they are: the frame leaves rank 0 as the workers' pieces, drawn at their
offsets, and rank 0 never touches a pixel.

A worker answers its subtasks in the order it got them, so the console knows
what the next answer of each worker is and posts one receive per worker with
a buffer of that size.  A worker that stops answering (``worker_timeout``
seconds with subtasks pending) is declared dead and its subtasks go to the
others; under MPI a killed process ends the whole job (the launcher's doing).
"""

from __future__ import annotations

import pickle
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from ..composite.blend import empty_partial
from ..decompose.balance import DEFAULT_ALPHA, Balancer, equal_strips, row_costs
from ..errors import ParallelError, SceneError
from ..model.image import Partial
from ..model.scene import Scene
from ..render import finish
from ..transport.wire import Scratch, max_message_bytes, place
from .base import STOP, Piece

TAG_CONTROL, TAG_RESULT = 11, 12
CONTROL_BYTES = 1 << 20
PREFIX = 5  # float64: frame, task, seconds, samples, encode seconds
#: the tag of a frame whose subtasks come back as pixels (not encoded on the workers)
NOT_ENCODED = "not-encoded"

SCHEMES = {
    "simple": {"depth": 1, "pipelined": False},
    "preassign": {"depth": 2, "pipelined": False},
    "pipelined": {"depth": 2, "pipelined": True},
}
MODES = ("strips", "tiles")


def answer_bytes(rect) -> int:
    """Bound of a worker's answer for ``rect``: its pixels on the wire, or an
    encoded piece (8-bit RGB through any codec of the table stays below it)."""
    npix = (rect[2] - rect[0]) * (rect[3] - rect[1])
    return max(max_message_bytes(rect, "color"), 4 * npix + (1 << 16))


def control(comm, dest: int, msg: dict) -> Any:
    data = np.frombuffer(pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL), np.uint8)
    if data.nbytes > CONTROL_BYTES:
        raise SceneError(f"control message of {data.nbytes} bytes exceeds {CONTROL_BYTES}")
    return comm.isend(data, dest, TAG_CONTROL)


@dataclass
class _Frame:
    id: int
    scene: Scene
    tag: Any
    image: Partial
    opened: float
    tasks: dict[int, tuple] = field(default_factory=dict)   # task -> rect
    done: set = field(default_factory=set)
    owner: dict[int, int] = field(default_factory=dict)     # task -> worker it went to
    work: dict[int, float] = field(default_factory=dict)    # worker -> samples
    secs: dict[int, float] = field(default_factory=dict)    # worker -> seconds
    pixels: dict[int, int] = field(default_factory=dict)    # worker -> pixels
    nbytes: dict[int, int] = field(default_factory=dict)    # worker -> bytes of its answers
    strips: list | None = None
    finished: float | None = None
    #: the workers' encoded pieces (task -> Piece) when the frame is encoded on them
    pieces: dict[int, Any] | None = None
    enc: dict[int, float] = field(default_factory=dict)     # worker -> encode seconds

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
        if comm.size < 2:
            raise ParallelError("a sort-first console needs at least one worker")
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
        self.balancer = Balancer(len(self.workers), alpha)
        self.index = {w: i for i, w in enumerate(self.workers)}
        self.records: list[dict] = []
        self.events: list[str] = []
        self.worker_stats: dict[int, dict] = {}
        self._row_cost: np.ndarray | None = None
        self.scratch = Scratch()
        self.t_start = time.perf_counter()

    # -- subtasks -------------------------------------------------------------------
    def _open(self, fid: int, scene: Scene, tag: Any, ahead: list, queues: dict, shared: deque,
              encoded: bool = False) -> _Frame:
        w, h = scene.size
        fr = _Frame(fid, scene, tag, None if encoded else empty_partial(scene.method, (w, h)), time.perf_counter(),
                    pieces={} if encoded else None)
        for wk in sorted(self.alive):
            control(self.comm, wk, {"op": "frame", "id": fid, "scene": scene, "ahead": ahead,
                                    "tag": tag if encoded else NOT_ENCODED})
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

    def run(self, next_frame: Callable[[bool], Any], deliver: Callable[[int, Scene, Any, Any, dict], Any],
            encoded: bool = False) -> None:
        """Render frames until ``next_frame(idle)`` answers :data:`STOP`.

        ``next_frame(idle)`` gives ``(frame id, scene, tag, upcoming time steps)``
        (the workers read those ahead), or None when there
        is nothing new (``idle``: no frame is in flight, so it may wait a
        little); ``deliver(id, scene, tag, image, record)`` gets the frames in order
        (with ``encoded``, the list of the workers' encoded pieces instead of the image).
        """
        comm = self.comm
        queues: dict[int, deque] = {wk: deque() for wk in self.workers}
        shared: deque = deque()
        outstanding: dict[int, list] = {wk: [] for wk in self.workers}
        last_heard = {wk: time.perf_counter() for wk in self.workers}
        frames: dict[int, _Frame] = {}
        order: deque = deque()  # frame ids in the order they are delivered
        reqs: dict[int, Any] = {}
        stopping = False
        while not stopping or frames:
            while not stopping and len(frames) < self.in_flight:
                nxt = next_frame(not frames)
                if nxt is STOP:
                    stopping = True
                elif nxt is not None:
                    fid, scene, tag, ahead = nxt
                    frames[fid] = self._open(fid, scene, tag, ahead, queues, shared, encoded)
                    order.append(fid)
                if nxt is None or nxt is STOP:
                    break
            if not frames:
                continue
            self._assign(frames, queues, shared, outstanding, last_heard)
            for wk in self.alive:
                if outstanding[wk] and wk not in reqs:
                    fid, t = outstanding[wk][0]
                    size = PREFIX * 8 + answer_bytes(frames[fid].tasks[t])
                    reqs[wk] = comm.irecv(self.scratch.get(("res", wk), size), wk, TAG_RESULT)
            live = [wk for wk in sorted(self.alive) if wk in reqs]
            got = comm.waitany([reqs[wk] for wk in live], timeout=0.5) if live else None
            now = time.perf_counter()
            if got is None:
                for wk in sorted(self.alive):
                    if outstanding[wk] and now - last_heard[wk] > self.worker_timeout:
                        self._declare_dead(wk, outstanding, queues, shared, frames)
                        reqs.pop(wk, None)
                if not self.alive:
                    raise ParallelError("every sort-first worker stopped answering")
                continue
            j, nbytes = got
            wk = live[j]
            del reqs[wk]
            last_heard[wk] = now
            self._receive(wk, self.scratch.get(("res", wk), nbytes), outstanding, frames, now)
            while order and frames[order[0]].complete:
                fr = frames.pop(order.popleft())
                record = self._record(fr)
                if fr.pieces is not None:
                    img = [fr.pieces[t] for t in sorted(fr.pieces)]
                else:
                    img = finish(fr.image, fr.scene.transfer_function)
                    img.stats["sort_first"] = record
                deliver(fr.id, fr.scene, fr.tag, img, record)

    def _assign(self, frames, queues, shared, outstanding, last_heard) -> None:
        for wk in sorted(self.alive):
            while len(outstanding[wk]) < self.depth:
                q = queues[wk] if self.mode == "strips" else shared
                if not q:
                    break
                fid, t = q.popleft()
                fr = frames.get(fid)
                if fr is None or t in fr.done:
                    continue
                fr.owner[t] = wk
                control(self.comm, wk, {"op": "task", "frame": fid, "task": t, "rect": fr.tasks[t]})
                if not outstanding[wk]:
                    last_heard[wk] = time.perf_counter()
                outstanding[wk].append((fid, t))

    def _receive(self, wk: int, data: np.ndarray, outstanding, frames, now: float) -> None:
        fid, t, secs, samples, enc_s = data[:PREFIX * 8].view(np.float64)
        fid, t = int(fid), int(t)
        if (fid, t) in outstanding[wk]:
            outstanding[wk].remove((fid, t))
        fr = frames.get(fid)
        if fr is None or t in fr.done:
            return  # a late answer for a subtask done elsewhere
        if fr.pieces is not None:
            fr.pieces[t] = Piece(tuple(fr.tasks[t]), data[PREFIX * 8:].tobytes(), float(enc_s))
            fr.enc[wk] = fr.enc.get(wk, 0.0) + float(enc_s)
        else:
            # the tasks tile the frame and each is taken once (above): a strip lands
            # on pixels still transparent, so it is copied into place, not blended
            place(data[PREFIX * 8:], fr.image, self.scratch, ("dec", wk), expect=tuple(fr.tasks[t]))
        fr.done.add(t)
        fr.work[wk] = fr.work.get(wk, 0.0) + samples
        fr.secs[wk] = fr.secs.get(wk, 0.0) + secs
        r = fr.tasks[t]
        fr.pixels[wk] = fr.pixels.get(wk, 0) + (r[2] - r[0]) * (r[3] - r[1])
        fr.nbytes[wk] = fr.nbytes.get(wk, 0) + int(data.nbytes)
        if fr.complete:
            fr.finished = now
            self._learn(fr)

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
            self._row_cost = row_costs(fr.scene.height, fr.strips, work)

    def _record(self, fr: _Frame) -> dict:
        total_px = fr.scene.width * fr.scene.height
        total_work = sum(fr.work.values()) or 1.0
        rec = {
            "frame": fr.id, "opened": fr.opened - self.t_start, "finished": fr.finished - self.t_start,
            "delivered": time.perf_counter() - self.t_start, "response": fr.finished - fr.opened,
            "share_pixels": {wk: fr.pixels.get(wk, 0) / total_px for wk in self.workers},
            "share_work": {wk: fr.work.get(wk, 0.0) / total_work for wk in self.workers},
            "seconds": {wk: fr.secs.get(wk, 0.0) for wk in self.workers},
            "encode": {wk: fr.enc.get(wk, 0.0) for wk in self.workers},
            "samples": {wk: fr.work.get(wk, 0.0) for wk in self.workers},
            "bytes": {wk: fr.nbytes.get(wk, 0) for wk in self.workers},
            "estimate": {wk: float(self.balancer.p[self.index[wk]]) for wk in self.workers},
            "tasks": len(fr.tasks), "strips": fr.strips,
        }
        self.records.append(rec)
        return rec

    def pause(self) -> None:
        """End a batch of frames: the workers return to their callers."""
        for wk in sorted(self.alive):
            control(self.comm, wk, {"op": "pause"})

    def stop(self) -> None:
        """End the run: every live worker answers with its statistics."""
        comm = self.comm
        for wk in sorted(self.alive):
            control(comm, wk, {"op": "stop"})
        pending = sorted(self.alive)
        reqs = {wk: comm.irecv(self.scratch.get(("stats", wk), CONTROL_BYTES), wk, TAG_RESULT) for wk in pending}
        deadline = time.perf_counter() + max(self.worker_timeout, 5.0)
        while pending and time.perf_counter() < deadline:
            got = comm.waitany([reqs[wk] for wk in pending], timeout=0.5)
            if got is None:
                continue
            j, nbytes = got
            wk = pending[j]
            data = self.scratch.get(("stats", wk), nbytes)
            if data[:8].view(np.float64)[0] == -1.0:
                self.worker_stats[wk] = pickle.loads(data[PREFIX * 8:].tobytes())
                pending.pop(j)
            else:  # an answer still under way for a subtask that was done elsewhere
                reqs[wk] = comm.irecv(self.scratch.get(("stats", wk), CONTROL_BYTES), wk, TAG_RESULT)

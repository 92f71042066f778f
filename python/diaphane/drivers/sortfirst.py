"""Sort-first (image-parallel) rendering: a console hands out strips or tiles of
the image to workers that each hold the whole volume.

Rank 0 is the console (:mod:`.console`): it announces each frame's scene to the
workers, sends them subtasks — rectangles of the image — and assembles what
they return.  Workers render their rectangle with the single-process renderer
(so assembled frames equal it exactly) and send it back.  The driver keeps the
console (its balancer, its estimate of every worker's speed) and the workers'
volumes for the whole run, so an interactive session balances as a
benchmark does.
"""

from __future__ import annotations

import dataclasses

import pickle
import time
from collections import deque
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from ..errors import ParallelError
from ..io.pyramid import level_volume
from ..model.camera import Camera
from ..model.image import Image
from ..model.scene import Scene
from ..model.volume import Domain, Volume
from ..render import finish, render_scene_partial, resolve_renderer
from ..render.gpu_device import resolve_gpu_device
from ..transport.wire import Scratch, encode as encode_piece, encoded_size, max_message_bytes
from .base import STOP, Driver, Frame, Piece, Source, ahead_of, pull, whole_stats
from .console import CONTROL_BYTES, MODES, NOT_ENCODED as _NOT_ENCODED, PREFIX, SCHEMES, TAG_CONTROL, TAG_RESULT
from .console import Console
from .steps import StepData

__all__ = ["Console", "MODES", "SCHEMES", "SortFirstDriver", "orbit", "render_sort_first"]


def volume_domain(source: Any, value_range=None, histogram=None) -> Domain:
    """The domain of a source every rank holds whole (its value range over all
    steps, and the histogram of the data-aware default)."""
    if not isinstance(source, Volume) and not hasattr(source, "dims"):  # a mesh, a mesh series
        d = source.domain
        return d if value_range is None else dataclasses.replace(d, value_range=tuple(value_range))
    if value_range is None or histogram is None:
        vr, hist = whole_stats(source, value_range)
        value_range = vr if value_range is None else value_range
        histogram = hist if histogram is None else histogram
    if isinstance(source, Volume):
        return dataclasses.replace(source.domain, histogram=tuple(histogram))
    return Domain(source.dims, source.spacing, source.origin, value_range,
                  getattr(source, "name", None) or getattr(source, "path", None), int(getattr(source, "n_steps", 1)),
                  getattr(source, "direction", None), histogram, getattr(source, "modality", None))


class Worker:
    """A worker rank: renders the subtasks the console sends until it says pause or stop.

    Test hooks standing in for unequal machines: ``slowdown`` > 1 sleeps
    ``(slowdown - 1)`` times each render's duration after it; with
    ``sleep_per_sample`` a subtask takes ``slowdown × (render + sleep_per_sample ×
    samples)`` (a cost model that dominates the real render, so that
    measurements on a small shared machine are not drowned by its noise).  ``die_after`` stops
    answering after that many subtasks (failure handling).
    """

    def __init__(self, comm, volume_at: Callable[[int], Any], plan: Callable[[list], None], *, slowdown: float = 1.0,
                 threads: int | None = None, tile: Sequence[int] | None = None, die_after: int | None = None,
                 sleep_per_sample: float | None = None, renderer: str | None = None,
                 gpu_device: int | None = None) -> None:
        self.comm, self.volume_at, self.plan = comm, volume_at, plan
        self.slowdown, self.threads, self.tile = slowdown, threads, tile
        self.die_after, self.sleep_per_sample, self.renderer = die_after, sleep_per_sample, renderer
        self.gpu_device = gpu_device
        self.scenes: dict[int, Scene] = {}
        self.tags: dict[int, Any] = {}
        self.encode = None
        self.buf = np.empty(CONTROL_BYTES, np.uint8)
        self.scratch = Scratch()
        self.sends: deque = deque()
        self.stats = {"rank": comm.rank, "tasks": 0, "busy": 0.0, "idle": 0.0, "samples": 0}
        self.dead = False
        self.stopped = False

    def serve(self, encode=None) -> dict:
        """Answer the console until it pauses or stops the run; returns the statistics.
        With ``encode``, the subtasks of frames the console marks as encoded go back
        as compressed 8-bit pieces (this worker compresses its strip), not as pixels."""
        self.encode = encode
        comm = self.comm
        while not self.dead and not self.stopped:
            t0 = time.perf_counter()
            n = comm.irecv(self.buf, 0, TAG_CONTROL).wait()
            self.stats["idle"] += time.perf_counter() - t0
            msg = pickle.loads(self.buf[:n].tobytes())
            op = msg["op"]
            if op == "frame":
                self.scenes[msg["id"]] = msg["scene"]
                self.tags[msg["id"]] = msg.get("tag", _NOT_ENCODED)
                self.plan([msg["scene"].time_step] + list(msg["ahead"]))
                for old in [f for f in self.scenes if f < msg["id"] - 64]:
                    del self.scenes[old]
                    self.tags.pop(old, None)
            elif op == "task":
                if self.die_after is not None and self.stats["tasks"] >= self.die_after:
                    # stop answering, as a hung or lost worker would (test hook)
                    self.stats["died"] = True
                    self.dead = True
                    break
                self._task(msg)
            elif op == "pause":
                break
            elif op == "stop":
                for s in self.sends:
                    s.wait()
                payload = np.frombuffer(pickle.dumps(self.stats), np.uint8)
                head = np.zeros(PREFIX, np.float64)
                head[:2] = -1.0
                head = head.view(np.uint8)
                comm.isend(np.concatenate([head, payload]), 0, TAG_RESULT).wait()
                self.stopped = True
            else:
                raise ParallelError(f"rank {comm.rank}: unknown control message {op!r}")
        return self.stats

    def _task(self, msg: dict) -> None:
        scene = self.scenes[msg["frame"]]
        t1 = time.perf_counter()
        part = render_scene_partial(level_volume(self.volume_at(scene.time_step), scene.level, scene.time_step),
                                    scene, rect=msg["rect"], threads=self.threads, tile=self.tile,
                                    renderer=self.renderer, gpu_device=self.gpu_device)
        secs = time.perf_counter() - t1
        samples = int(part.stats["samples"])
        if self.sleep_per_sample:
            # the subtask costs slowdown × (render + sleep_per_sample per sample)
            time.sleep((self.slowdown - 1.0) * secs + self.slowdown * self.sleep_per_sample * samples)
            secs = time.perf_counter() - t1
        elif self.slowdown > 1.0:
            time.sleep((self.slowdown - 1.0) * secs)
            secs = time.perf_counter() - t1
        self.stats["tasks"] += 1
        self.stats["busy"] += secs
        self.stats["samples"] += samples
        while len(self.sends) >= 2:
            self.sends.popleft().wait()
        slot = self.stats["tasks"] % 2
        rect = tuple(part.rect)
        tag = self.tags.get(msg["frame"], _NOT_ENCODED)
        enc_s = 0.0
        if tag is not _NOT_ENCODED and self.encode is not None:
            # the worker compresses its own strip: the console only forwards the bytes
            t2 = time.perf_counter()
            data = self.encode(finish(part, scene.transfer_function), scene, tag)
            enc_s = time.perf_counter() - t2
            self.stats["encode"] = self.stats.get("encode", 0.0) + enc_s
            out = self.scratch.get(("result", slot), PREFIX * 8 + len(data))
            out[PREFIX * 8:] = np.frombuffer(data, np.uint8)
            n_body = len(data)
        else:
            out = self.scratch.get(("result", slot), PREFIX * 8 + max_message_bytes(rect, part.kind))
            encode_piece(part, rect, (msg["frame"], msg["task"]), out[PREFIX * 8:])
            n_body = encoded_size(out[PREFIX * 8:])
        out[:PREFIX * 8].view(np.float64)[:] = (msg["frame"], msg["task"], secs, samples, enc_s)
        self.sends.append(self.comm.isend(out[:PREFIX * 8 + n_body], 0, TAG_RESULT))


class SortFirstDriver(Driver):
    """One rank's part of a sort-first run: the console on rank 0, a worker elsewhere.

    ``division`` is the console's work division (``strips`` or ``tiles``);
    ``console`` options: scheme, frames_in_flight, tile (subtask size), alpha,
    balance, worker_timeout (:class:`~.console.Console`).  ``render_tile``
    is the renderer's task shape; ``renderer`` this rank's backend (or
    ``{rank: name}``).  The test hooks ``slow``, ``die_after`` (per rank) and
    ``sleep_per_sample`` stand in for unequal and failing machines.
    """

    mode = "sort-first"

    def __init__(self, comm, source: Any, *, threads: int | None = None, render_tile: Sequence[int] | None = None,
                 renderer: str | dict | None = None, gpu_device: Any = None, slow: dict[int, float] | None = None,
                 die_after: dict[int, int] | None = None, sleep_per_sample: float | None = None,
                 budget: int = 1 << 30, prefetch: bool = True, read_delay: Callable[[int], float] | None = None,
                 telemetry: Any = None, value_range=None, histogram=None, division: str = "strips",
                 **console: Any) -> None:
        stats = (value_range, histogram)
        if comm.rank == 0 and comm.size > 1 and value_range is None and not isinstance(source, Volume):
            d = volume_domain(source)
            stats = (d.value_range, d.histogram)
        if comm.size > 1:
            stats = comm.bcast(stats, 0)
        super().__init__(comm, volume_domain(source, *stats), telemetry=telemetry)
        if isinstance(renderer, dict):
            renderer = renderer.get(comm.rank, "cpu")
        self.renderer = None if renderer is None else resolve_renderer(renderer)
        self.gpu_device = resolve_gpu_device(gpu_device, comm)
        self.threads, self.render_tile = threads, render_tile
        self.source = source
        works = comm.size > 1 and comm.rank != 0
        self.data = StepData(self._whole(source), None, budget=budget, prefetch=prefetch,
                             read_delay=read_delay) if works else None
        self.console = Console(comm, mode=division, **console) if comm.rank == 0 and comm.size > 1 else None
        self._alone = None
        if comm.size == 1:
            from .single import SingleDriver
            self._alone = SingleDriver(comm, self._whole(source), threads=threads, tile=render_tile,
                                       renderer=renderer, gpu_device=gpu_device, budget=budget, prefetch=prefetch,
                                       read_delay=read_delay)
            self._alone.mode = self.mode
        self.worker = None
        if comm.rank != 0:
            self.worker = Worker(comm, self._volume_at, self._plan, slowdown=(slow or {}).get(comm.rank, 1.0), threads=threads,
                                 tile=render_tile, die_after=(die_after or {}).get(comm.rank),
                                 sleep_per_sample=sleep_per_sample, renderer=self.renderer,
                                 gpu_device=self.gpu_device)

    @staticmethod
    def _whole(source: Any) -> Any:
        """Memory-map a one-step file instead of reading it into memory."""
        if hasattr(source, "read_brick") and getattr(source, "n_steps", 1) == 1:
            return source.volume(0)
        return source

    def _volume_at(self, t: int) -> Volume:
        return self.data.hold(t, self._wrap)

    def _wrap(self, arr, t: int) -> Volume:
        if not isinstance(arr, np.ndarray):  # the in-memory volume or mesh itself
            return arr
        return Volume(arr, self.domain.spacing, self.domain.origin, self.domain.direction, name=f"step {t}")

    def _plan(self, steps: list) -> None:
        if self.n_steps > 1:
            self.data.plan(steps)

    def run(self, source: Source | None, deliver, *, encode=None, follow: bool) -> None:
        if self.comm.size == 1:  # one rank: the single-process driver renders every frame
            return self._alone.run(source, lambda fr: self.emit(fr, deliver), encode=encode, follow=follow)
        if self.worker is not None:
            if not self.worker.dead:
                self.worker.serve(encode)
            return None

        def next_frame(idle: bool):
            s = pull(source, 0.05 if idle and follow else 0.0)
            if s is STOP or s is None:
                return s
            return self.next_id(), self.resolve(s), source.tag(s), ahead_of(source)

        def done(fid, scene, tag, img, rec):
            self.emit(self._frame(fid, scene, tag, img, rec), deliver)

        self.console.run(next_frame, done, encoded=encode is not None)
        self.console.pause()

    def _frame(self, fid, scene, tag, img: Image | list[Piece], rec: dict) -> Frame:
        pieces = img if isinstance(img, list) else None
        img = None if pieces is not None else img
        workers = self.console.workers
        shares = [rec["share_pixels"][w] for w in workers]
        base = {"frame": fid, "mode": self.mode, "ranks": self.comm.size, "time_step": scene.time_step,
                "shares": shares, "composite": 0.0, "gather": 0.0}
        records = [dict(base, rank=0, render=0.0, encode=0.0, samples=0, bytes_sent=0,
                        response=rec["response"], scheme=self.console.scheme, work_division=self.console.mode)]
        for w in workers:
            records.append(dict(base, rank=w, render=rec["seconds"][w], encode=rec["encode"][w],
                                samples=int(rec["samples"][w]),
                                bytes_sent=rec["bytes"][w], share=rec["share_pixels"][w], estimate=rec["estimate"][w]))
        self.records.append(records[0])
        return Frame(fid, scene, image=img, pieces=pieces, records=records, tag=tag)

    def histogram(self, bins: int):
        whole = self._whole(self.source)
        if self.comm.rank != 0 or not isinstance(whole, Volume):
            return None
        lo, hi = self.domain.value_range
        return whole.native().histogram(lo, hi if hi > lo else lo + 1.0, bins)

    @property
    def worker_stats(self) -> dict:
        return self.worker.stats if self.worker is not None else {}

    def close(self) -> None:
        if self.closed:
            return
        if self.console is not None:
            self.console.stop()
        elif self.worker is not None and not self.worker.dead and not self.worker.stopped:
            self.worker.serve()
        if self.data is not None:
            self.data.close()
        if self._alone is not None:
            self._alone.close()
        super().close()


def render_sort_first(comm, volume: Any, scenes: Iterable[Scene], **options: Any) -> list[Image] | dict:
    """Every rank calls this: rank 0 runs the console and returns the frames in
    order; workers serve and return their statistics.  With one rank, the frames
    are rendered locally.  ``options`` go to :class:`SortFirstDriver` (``tile``
    is the subtask size; ``render_tile`` the renderer's task shape)."""
    if "mode" in options:  # the console's name for the work division
        options["division"] = options.pop("mode")
    driver = SortFirstDriver(comm, volume, **options)
    try:
        images = driver.frames(list(scenes))
    finally:
        driver.close()
    if comm.rank == 0:
        if driver.console is not None:
            render_sort_first.last_console = driver.console  # type: ignore[attr-defined]
        return images
    return driver.worker_stats


def orbit(camera: Camera, frames: int, degrees: float = 360.0) -> list[Camera]:
    """``frames`` cameras turning ``degrees`` about the view-up axis."""
    return [camera.orbit(degrees * i / frames, 0.0) for i in range(frames)]

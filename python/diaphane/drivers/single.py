"""One process renders every frame (all its cores): the embedded default.

The driver keeps the volume of the time step in use (and with it the macrocell
grid built for it) from frame to frame; a series' next steps are read ahead
within the memory budget while the current one renders.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Sequence

import numpy as np

from ..model.volume import Volume
from ..render import render_scene, resolve_renderer
from .base import STOP, Driver, Frame, Piece, Source, pull
from .sortfirst import volume_domain
from .steps import StepData


class SingleDriver(Driver):
    """Frames rendered in this process.

    Parameters
    ----------
    comm : a one-rank communicator (other ranks of a run have nothing to do)
    source : a :class:`~diaphane.Volume`, a file source or a series
    threads, tile, renderer, gpu_budget, progress : backend options of
        :func:`diaphane.render`
    budget, prefetch, read_delay : how a series' steps are read ahead
    """

    mode = "single"

    def __init__(self, comm, source: Any, *, threads: int | None = None, tile: Sequence[int] | None = None,
                 renderer: str | None = None, gpu_budget: int | None = None,
                 progress: Callable[[int, int], Any] | None = None, budget: int = 1 << 30,
                 prefetch: bool = True, read_delay: Callable[[int], float] | None = None,
                 telemetry: Any = None, **_: Any) -> None:
        if hasattr(source, "read_brick") and getattr(source, "n_steps", 1) == 1:
            source = source.volume(0)  # memory-mapped where the format allows (a mesh series: the mesh)
        super().__init__(comm, volume_domain(source), telemetry=telemetry)
        self.source = source
        self.threads, self.tile, self.gpu_budget, self.progress = threads, tile, gpu_budget, progress
        self.renderer = None if renderer is None else resolve_renderer(renderer)
        self.data = StepData(source, None, budget=budget, prefetch=prefetch, read_delay=read_delay)

    def volume_at(self, t: int) -> Volume:
        """The volume of step ``t`` (its macrocell grid kept while it is the current step)."""
        return self.data.hold(t, self._wrap)

    def _wrap(self, arr, t: int) -> Volume:
        if not isinstance(arr, np.ndarray):  # the in-memory volume or mesh itself
            return arr
        return Volume(arr, self.domain.spacing, self.domain.origin, self.domain.direction, name=f"step {t}")

    def histogram(self, bins: int):
        if not isinstance(self.source, Volume) and not hasattr(self.source, "read_brick"):
            return None  # a mesh
        lo, hi = self.domain.value_range
        return self.volume_at(0).native().histogram(lo, hi if hi > lo else lo + 1.0, bins)

    def ready(self, t: int) -> bool:
        """Whether step ``t`` can render without waiting for its data."""
        return self.data.in_memory or t in self.data.loaded

    def run(self, source: Source | None, deliver, *, encode=None, follow: bool) -> None:
        while True:
            s = pull(source, 0.05)
            if s is STOP:
                return
            if s is None:
                continue
            scene, fid, tag = self.resolve(s), self.next_id(), source.tag(s)
            t0 = time.perf_counter()
            fresh = self.data.current is None or self.data.current[0] != scene.time_step
            vol = self.volume_at(scene.time_step)
            read0 = self.data.last_read[0] if fresh else 0.0
            if self.n_steps > 1:
                self.data.plan([t for t in (source.ahead(k) for k in (1, 2, 3)) if t is not None])
            t1 = time.perf_counter()
            img = render_scene(vol, scene, threads=self.threads, tile=self.tile, renderer=self.renderer,
                               gpu_budget=self.gpu_budget, progress=self.progress)
            t2 = time.perf_counter()
            pieces, enc = None, 0.0
            if encode is not None:
                data = encode(img, scene, tag)
                enc = time.perf_counter() - t2
                pieces = [Piece((0, 0, scene.width, scene.height), data, enc)]
            rec = {"frame": fid, "mode": self.mode, "rank": 0, "ranks": 1, "time_step": scene.time_step,
                   "read": read0, "read_wait": t1 - t0, "render": t2 - t1, "composite": 0.0, "gather": 0.0,
                   "encode": enc, "samples": int(img.stats.get("samples", 0)), "bytes_sent": 0,
                   "renderer": img.stats.get("renderer")}
            self.records.append(rec)
            self.emit(Frame(fid, scene, image=img, pieces=pieces, records=[rec], tag=tag), deliver)

    def close(self) -> None:
        self.data.close()
        super().close()

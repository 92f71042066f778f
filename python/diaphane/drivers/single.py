"""One process renders every frame (all its cores): the embedded default.

The driver keeps the volume of the time step in use (and with it the macrocell
grid built for it) from frame to frame; a series' next steps are read ahead
within the memory budget while the current one renders.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Sequence

import numpy as np

from ..model.scene import Scene
from ..model.volume import Domain, Volume
from ..render import finish, render_scene, resolve_renderer
from ..render.gpu_device import resolve_gpu_device
from .base import STOP, Driver, Frame, Piece, Source, pull
from .levels import LevelData
from .sortfirst import volume_domain
from .steps import StepData


class SingleDriver(Driver):
    """Frames rendered in this process.

    Parameters
    ----------
    comm : a one-rank communicator (other ranks of a run have nothing to do)
    source : a :class:`~diaphane.Volume`, a file source or a series
    threads, tile, renderer, gpu_budget, gpu_device, progress : backend options
        of :func:`diaphane.render` (``gpu_device="auto"``: by local rank)
    budget, prefetch, read_delay : how a series' steps are read ahead
    memory_budget : bytes of voxels to hold at once: the data is rendered out of
        core, brick by brick through a cache (:mod:`diaphane.render.bricked`),
        instead of being read whole
    brick : side of those bricks in voxels (default: from the chunks and the budget)
    """

    mode = "single"

    def __init__(self, comm, source: Any, *, threads: int | None = None, tile: Sequence[int] | None = None,
                 renderer: str | None = None, gpu_budget: int | None = None, gpu_device: Any = None,
                 progress: Callable[[int, int], Any] | None = None, budget: int = 1 << 30,
                 prefetch: bool = True, read_delay: Callable[[int], float] | None = None,
                 telemetry: Any = None, memory_budget: int | None = None, brick: int | None = None,
                 **_: Any) -> None:
        if memory_budget is None and hasattr(source, "read_brick") and getattr(source, "n_steps", 1) == 1:
            source = source.volume(0)  # memory-mapped where the format allows (a mesh series: the mesh)
        #: every level of the data (out of core with a memory budget)
        self.pyramid = LevelData(source, memory_budget=memory_budget, brick=brick)
        domain = volume_domain(source) if memory_budget is None else out_of_core_domain(source, self.pyramid)
        super().__init__(comm, domain, telemetry=telemetry)
        self.source = source
        self.threads, self.tile, self.gpu_budget, self.progress = threads, tile, gpu_budget, progress
        self.renderer = None if renderer is None else resolve_renderer(renderer)
        self.gpu_device = resolve_gpu_device(gpu_device, comm)
        self.data = StepData(source, None, budget=budget, prefetch=prefetch, read_delay=read_delay)

    def volume_at(self, t: int) -> Volume:
        """The volume of step ``t`` (its macrocell grid kept while it is the current step)."""
        return self.data.hold(t, self._wrap)

    def _wrap(self, arr, t: int) -> Volume:
        if not isinstance(arr, np.ndarray):  # the in-memory volume or mesh itself
            return arr
        return Volume(arr, self.domain.spacing, self.domain.origin, self.domain.direction, name=f"step {t}")

    @property
    def level_count(self) -> int:
        return self.pyramid.count

    def histogram(self, bins: int):
        if not isinstance(self.source, Volume) and not hasattr(self.source, "read_brick"):
            return None  # a mesh
        lo, hi = self.domain.value_range
        if self.pyramid.ooc is not None:
            return self.pyramid.histogram(lo, hi if hi > lo else lo + 1.0, bins)
        return self.volume_at(0).native().histogram(lo, hi if hi > lo else lo + 1.0, bins)

    def ready(self, t: int) -> bool:
        """Whether step ``t`` can render without waiting for its data."""
        return self.pyramid.ooc is not None or self.data.in_memory or t in self.data.loaded

    def run(self, source: Source | None, deliver, *, encode=None, follow: bool) -> None:
        while True:
            s = pull(source, 0.05)
            if s is STOP:
                return
            if s is None:
                continue
            scene, fid, tag = self.resolve(s), self.next_id(), source.tag(s)
            t0 = time.perf_counter()
            options = dict(threads=self.threads, tile=self.tile, renderer=self.renderer, gpu_budget=self.gpu_budget,
                           gpu_device=self.gpu_device, progress=self.progress)
            if self.pyramid.ooc is not None or scene.level > 0:
                read0, t1 = 0.0, t0
                img = self._render_level(scene, options)
            else:
                fresh = self.data.current is None or self.data.current[0] != scene.time_step
                vol = self.volume_at(scene.time_step)
                read0 = self.data.last_read[0] if fresh else 0.0
                if self.n_steps > 1:
                    self.data.plan([t for t in (source.ahead(k) for k in (1, 2, 3)) if t is not None])
                t1 = time.perf_counter()
                img = render_scene(vol, scene, **options)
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

    def _render_level(self, scene: Scene, options: dict):
        """A frame out of core, or of a coarser level of the data."""
        self.pyramid.levels.check(scene.level)
        if self.pyramid.ooc is None:
            # the level's own volume, with a scene that asks for no further level
            return render_scene(self.pyramid.volume(scene.level, scene.time_step), scene.replace(level=0), **options)
        options.pop("progress", None)
        part = self.pyramid.partial(scene, rect=(0, 0, scene.width, scene.height), **options)
        img = finish(part, scene.transfer_function)
        img.stats = dict(part.stats)
        return img

    def close(self) -> None:
        self.data.close()
        self.pyramid.close()
        super().close()


def out_of_core_domain(source: Any, data: LevelData) -> Domain:
    """The domain of a source rendered out of core: its value range from one pass
    over the bricks (a series: sampled over its steps)."""
    import math
    from ..model.defaults import HIST_BINS
    n = int(getattr(source, "n_steps", 1))
    if n > 1 and callable(getattr(source, "value_range", None)):
        vr = source.value_range()
        hist = source.histogram(HIST_BINS, vr)
    else:
        vr = data.value_range(0)
        lo, hi = vr
        hist = data.histogram(lo, hi if hi > lo else lo + 1.0, HIST_BINS) \
            if math.isfinite(lo) and math.isfinite(hi) else None
    return Domain(source.dims, source.spacing, source.origin, vr,
                  getattr(source, "name", None) or getattr(source, "path", None), n,
                  getattr(source, "direction", None), None if hist is None else tuple(int(c) for c in hist),
                  getattr(source, "modality", None))

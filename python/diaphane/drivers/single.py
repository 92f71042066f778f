"""One process renders every frame (all its cores): the embedded default.

The driver keeps the volume of the time step in use (and with it the macrocell
grid built for it) from frame to frame; a series' next steps are read ahead
within the memory budget while the current one renders.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Sequence

from ..model.volume import Volume
from ..render import render_scene, resolve_renderer
from ..render.gpu_device import resolve_gpu_device
from .base import STOP, Driver, Frame, Piece, Source, pull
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
    """

    mode = "single"

    def __init__(self, comm, source: Any, *, threads: int | None = None, tile: Sequence[int] | None = None,
                 renderer: str | None = None, gpu_budget: int | None = None, gpu_device: Any = None,
                 progress: Callable[[int, int], Any] | None = None, budget: int = 1 << 30,
                 prefetch: bool = True, read_delay: Callable[[int], float] | None = None,
                 telemetry: Any = None, **_: Any) -> None:
        if not isinstance(source, Volume) and getattr(source, "n_steps", 1) == 1:
            source = source.volume(0)  # memory-mapped where the format allows
        super().__init__(comm, volume_domain(source), telemetry=telemetry)
        self.source = source
        self.threads, self.tile, self.gpu_budget, self.progress = threads, tile, gpu_budget, progress
        self.renderer = None if renderer is None else resolve_renderer(renderer)
        self.gpu_device = resolve_gpu_device(gpu_device, comm)
        self.data = StepData(source, None, budget=budget, prefetch=prefetch, read_delay=read_delay)
        self._vol: tuple[int, Volume] | None = None

    def volume_at(self, t: int) -> Volume:
        if self._vol is not None and self._vol[0] == t:
            return self._vol[1]
        if self._vol is not None and not self.data.room_for(t):
            self.data.release(self._vol[0])  # the budget holds one step: give the old one back first
            self._vol = None
        arr, _, _ = self.data.get(t)
        vol = arr if isinstance(arr, Volume) else Volume(arr, self.domain.spacing, self.domain.origin,
                                                         name=f"step {t}")
        if self._vol is not None:
            self.data.release(self._vol[0])
        self._vol = (t, vol)
        return vol

    def histogram(self, bins: int):
        lo, hi = self.domain.value_range
        return self.volume_at(0).native().histogram(lo, hi if hi > lo else lo + 1.0, bins)

    def ready(self, t: int) -> bool:
        """Whether step ``t`` can render without waiting for its data."""
        return self.data.in_memory or t in self.data.loaded or (self._vol is not None and self._vol[0] == t)

    def run(self, source: Source | None, deliver, *, encode=None, follow: bool) -> None:
        while True:
            s = pull(source, 0.05)
            if s is STOP:
                return
            if s is None:
                continue
            scene, fid, tag = self.resolve(s), self.next_id(), source.tag(s)
            t0 = time.perf_counter()
            read0 = self.data.read_seconds.get(scene.time_step, 0.0) if self._vol is None or \
                self._vol[0] != scene.time_step else 0.0
            vol = self.volume_at(scene.time_step)
            if self.n_steps > 1:
                self.data.plan([t for t in (source.ahead(k) for k in (1, 2, 3)) if t is not None])
            t1 = time.perf_counter()
            img = render_scene(vol, scene, threads=self.threads, tile=self.tile, renderer=self.renderer,
                               gpu_budget=self.gpu_budget, gpu_device=self.gpu_device, progress=self.progress)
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

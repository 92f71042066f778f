"""Sort-last (data-parallel) rendering: each rank renders its own brick and the
partial images are composited in visibility order.

Per frame, on every rank::

    render its brick into the brick's screen rectangle
    allgather the non-empty rectangles      (everyone derives the same plan)
    visibility order of the kd-tree for this camera
    plan = strategy.plan(rects, order, size); piece = execute(plan)
    gather the pieces on the display rank, apply the colour map, done

A rank reads only its brick plus ghost layers (``Source.read_brick``), so its
memory is about its brick.  Defaults that depend on the data (the transfer
function's domain) are reduced across all ranks, never taken from one brick.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from .. import _native
from ..camera import Camera
from ..errors import ParallelError, SceneError
from ..image import Image
from ..render import Partial, finish, method_info, render_partial
from ..transfer import TransferFunction
from ..volume import Brick, Volume, grow_box
from .compositing import Scratch, execute, gather, resolve
from .decompose import KdTree, grid_split


def _meta(source: Any) -> tuple[tuple[int, int, int], np.dtype, tuple, tuple]:
    if isinstance(source, Volume):
        return source.dims, source.dtype, source.spacing, source.origin
    return tuple(source.dims), np.dtype(source.dtype), tuple(source.spacing), tuple(source.origin)


@dataclass
class Timeline:
    """Stage intervals of one frame on one rank, in seconds since the frame began."""

    t0: float = field(default_factory=time.perf_counter)
    events: list[tuple[str, float, float]] = field(default_factory=list)

    def stage(self, name: str):
        tl = self

        class _Stage:
            def __enter__(self):
                self.start = time.perf_counter()

            def __exit__(self, *exc):
                tl.events.append((name, self.start - tl.t0, time.perf_counter() - tl.t0))

        return _Stage()

    def seconds(self, name: str) -> float:
        return sum(b - a for n, a, b in self.events if n == name)


class SortLastRenderer:
    """One rank's part of a sort-last renderer (keep it across frames).

    Parameters
    ----------
    comm : a communicator (:mod:`diaphane.parallel.comm`)
    source : a :class:`~diaphane.Volume` (each rank takes a view of its brick) or
        a :class:`~diaphane.io.base.Source` (each rank reads only its brick)
    split : ``"kd"`` (kd-tree, any N) or ``"grid"`` (px·py·pz factorisation)
    weights : per-rank shares of the voxels (e.g. measured speeds)
    t : time step of the source
    brick : this rank's stored voxels, already read (the time-series prefetcher
        reads ahead); the renderer then reads nothing at start
    """

    def __init__(self, comm, source: Any, *, split: str = "kd", weights: Sequence[float] | None = None,
                 t: int = 0, renderer: str = "cpu", gpu_budget: int | None = None,
                 brick: np.ndarray | None = None) -> None:
        self.comm = comm
        self.source, self.split, self.t = source, split, t
        #: this rank's backend: ranks of one run may differ (a mixed CPU/GPU cluster)
        self.renderer, self.gpu_budget = renderer, gpu_budget
        self.dims, self.dtype, self.spacing, self.origin = _meta(source)
        if split == "kd":
            self.tree = KdTree(self.dims, comm.size, weights, self.spacing)
        elif split == "grid":
            if weights is not None:
                raise SceneError("weights apply to the kd-tree split only")
            self.tree = grid_split(self.dims, comm.size, self.spacing)
        else:
            raise SceneError(f"unknown split {split!r} (kd, grid)")
        self.weights = None if weights is None else list(weights)
        self._read_brick(brick)
        self.scratch = Scratch()
        self.frame = 0
        self._range: tuple[float, float] | None = None
        self.records: list[dict] = []

    def _read_brick(self, prefetched: np.ndarray | None = None) -> None:
        self.owned = self.tree.leaves[self.comm.rank]
        self.stored = grow_box(self.owned, self.dims, shading=True)
        t0 = time.perf_counter()
        if prefetched is not None:  # Brick checks that it is this stored box
            self.brick = Brick(prefetched, self.stored, self.owned, self.dims, self.spacing, self.origin)
        elif isinstance(self.source, Volume):
            self.brick = Brick.of(self.source, self.owned, shading=True)
        else:
            self.brick = Brick(self.source.read_brick(self.stored, self.t), self.stored, self.owned, self.dims,
                               self.spacing, self.origin)
        self.read_seconds = time.perf_counter() - t0

    def rebalance(self, frames: int = 3) -> list[float]:
        """Give faster ranks larger bricks: weights in proportion to each rank's
        measured speed (voxels of its brick per second of rendering, median of
        the last ``frames`` frames), a new kd-tree, and each rank reads its new
        brick.  Every rank calls this together; returns the weights."""
        import statistics
        recent = [r["render"] for r in self.records[-frames:] if r["render"] > 0]
        secs = statistics.median(recent) if recent else 0.0
        vox = float(np.prod([hi - lo for lo, hi in self.owned]))
        speeds = self.comm.allgather(vox / secs if secs > 0 else 0.0)
        known = [s for s in speeds if s > 0]
        if not known:
            return list(self.weights or [1.0] * self.comm.size)
        fill = statistics.median(known)
        w = [s if s > 0 else fill for s in speeds]
        total = sum(w)
        self.weights = [x / total for x in w]
        if self.split != "kd":
            raise SceneError("rebalancing needs the kd-tree split")
        self.tree = KdTree(self.dims, self.comm.size, self.weights, self.spacing)
        self._read_brick()
        return self.weights

    # -- data-wide quantities -----------------------------------------------------
    def value_range(self) -> tuple[float, float]:
        """Finite min/max over the whole volume (reduced across ranks)."""
        if self._range is None:
            lo, hi, _ = self.brick.native().value_range()
            ranges = self.comm.allgather((lo, hi))
            los = [a for a, _ in ranges if math.isfinite(a)]
            his = [b for _, b in ranges if math.isfinite(b)]
            if not los:
                raise SceneError("the volume has no finite value; give a transfer function")
            self._range = (min(los), max(his))
        return self._range

    def default_tf(self) -> TransferFunction:
        lo, hi = self.value_range()
        return TransferFunction.default((lo, hi if hi > lo else lo + 1.0))

    # -- one frame ------------------------------------------------------------------
    def _agree(self, settings: dict) -> None:
        """Every rank must render the same scene; name the first that does not."""
        mine = {"dims": list(self.dims), "dtype": str(self.dtype), "spacing": list(self.spacing),
                "origin": list(self.origin), **settings}
        everyone = self.comm.allgather(mine)
        ref = everyone[0]
        for r, other in enumerate(everyone):
            for key in ref:
                if other.get(key) != ref[key]:
                    raise ParallelError(f"rank {r} disagrees with rank 0 on {key}: {other.get(key)!r} "
                                        f"instead of {ref[key]!r}")

    def render(self, camera: Camera, tf: TransferFunction | None, width: int, height: int, *,
               strategy: str = "auto", method: str = "composite", step: float = 0.5, shading: Any = False,
               early_termination: Any = 0.99, crop: Any = None, crop_space: str = "world", root: int = 0,
               threads: int | None = None, options: dict | None = None, sync: bool = False) -> Image | None:
        """Render one frame; returns the image on ``root`` and None on the other ranks.

        ``sync`` puts a barrier between rendering and compositing, so that the
        composite time measures compositing alone, not waiting for slower
        renderers (for benchmarks; a frame is faster without it).
        """
        comm = self.comm
        tl = Timeline()
        if tf is None:
            tf = self.default_tf()
        info = method_info(method)
        strat = resolve(strategy, comm.size, int(width) * int(height))
        sh = shading.to_dict() if hasattr(shading, "to_dict") else shading
        self._agree({"camera": camera.to_dict(), "tf": tf.to_dict(), "method": info["name"],
                     "strategy": strat.name, "size": [int(width), int(height)], "step": float(step),
                     "shading": sh, "early_termination": early_termination,
                     "crop": None if crop is None else [list(crop[0]), list(crop[1])], "root": root,
                     "options": dict(options or {})})
        counters0 = comm.counters.snapshot()
        with tl.stage("render"):
            lo, hi = self.brick.bounds
            rect = _native.box_rect(camera.native(), int(width), int(height), lo, hi)
            if rect[2] > rect[0] and rect[3] > rect[1]:
                part = render_partial(self.brick, camera, tf, width, height, step=step, method=info["name"],
                                      shading=shading, early_termination=early_termination, crop=crop,
                                      crop_space=crop_space, rect=rect, threads=threads, renderer=self.renderer,
                                      gpu_budget=self.gpu_budget)
            else:
                part = Partial(info["name"], info["partial"], (0, 0, 0, 0), (int(width), int(height)), None,
                               stats={"samples": 0, "seconds": 0.0})
        if sync:
            with tl.stage("wait"):
                comm.barrier()
        with tl.stage("composite"):
            gathered = comm.allgather((part.bbox, int(_active(part))))
            rects = [g[0] if g[0] is not None else (0, 0, 0, 0) for g in gathered]
            order = self.tree.visibility_order(camera, self.origin)
            plan = strat.plan(rects, order, (int(width), int(height)), root=root, **(options or {}))
            piece = execute(comm, plan, part, self.scratch)
        counters_c = comm.counters.snapshot()
        with tl.stage("gather"):
            final = gather(comm, plan, piece, info["name"], root, self.scratch)
        image = None
        if comm.rank == root:
            with tl.stage("finish"):
                image = finish(final, tf)
        c1 = comm.counters.snapshot()
        record = {
            "frame": self.frame, "rank": comm.rank, "ranks": comm.size, "strategy": strat.name,
            "read": self.read_seconds if self.frame == 0 else 0.0,
            "render": tl.seconds("render"), "composite": tl.seconds("composite"), "sync": tl.seconds("wait"),
            "gather": tl.seconds("gather"), "wait": c1["wait_seconds"] - counters0["wait_seconds"],
            "total": time.perf_counter() - tl.t0,
            "bytes_sent": c1["bytes_sent"] - counters0["bytes_sent"],
            "bytes_recv": c1["bytes_recv"] - counters0["bytes_recv"],
            "messages": c1["messages_sent"] - counters0["messages_sent"],
            # of which the compositing itself (before the pieces are gathered)
            "composite_bytes_sent": counters_c["bytes_sent"] - counters0["bytes_sent"],
            "composite_bytes_recv": counters_c["bytes_recv"] - counters0["bytes_recv"],
            "samples": int((part.stats or {}).get("samples", 0)), "active_pixels": int(_active(part)),
            "rounds": len(plan.rounds), "timeline": list(tl.events), "width": int(width), "height": int(height),
            "renderer": (part.stats or {}).get("renderer", self.renderer),
            "brick_voxels": int(np.prod([hi - lo for lo, hi in self.owned])),
        }
        self.records.append(record)
        self.frame += 1
        if image is not None:
            image.stats.update({"sort_last": record, "strategy": strat.name, "ranks": comm.size})
        return image


def _active(p: Partial) -> int:
    if p.bbox is None:
        return 0
    if p.kind == "color":
        return int(np.count_nonzero(p.rgba[..., 3] > 0))
    return int(np.count_nonzero(p.count > 0))


def render_sort_last(comm, source: Any, camera: Camera | None, tf: TransferFunction | None, width: int,
                     height: int, **kwargs: Any) -> Image | None:
    """One sort-last frame (see :class:`SortLastRenderer`); the image on the display rank."""
    split = kwargs.pop("split", "kd")
    weights = kwargs.pop("weights", None)
    t = kwargs.pop("t", 0)
    renderer = kwargs.pop("renderer", "cpu")
    if isinstance(renderer, dict):  # per rank, e.g. {0: "gpu"}: a mixed cluster
        renderer = renderer.get(comm.rank, "cpu")
    r = SortLastRenderer(comm, source, split=split, weights=weights, t=t, renderer=renderer,
                         gpu_budget=kwargs.pop("gpu_budget", None))
    if camera is None:
        if isinstance(source, Volume):
            camera = Camera.fit(source, aspect=width / height)
        else:
            camera = Camera.fit(_Bounds(r), aspect=width / height)
    return r.render(camera, tf, width, height, **kwargs)


class _Bounds:
    """Just enough of a Volume for Camera.fit: the domain's bounds."""

    def __init__(self, r: SortLastRenderer) -> None:
        lo = r.origin
        hi = tuple(o + (n - 1) * s for o, n, s in zip(r.origin, r.dims, r.spacing))
        self.bounds = (lo, hi)

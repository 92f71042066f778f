"""Sort-last (data-parallel) rendering: each rank renders its own brick and the
partial images are composited in visibility order.

Per frame, on every rank::

    render its brick into the brick's screen rectangle
    allgather the non-empty rectangles      (everyone derives the same plan)
    visibility order of the kd-tree for this camera
    plan = strategy.plan(rects, order, size); piece = execute(plan)
    gather the pieces on the display rank, apply the colour map, done
    (or: colour and encode each rank's own piece, and send the bytes)

A rank reads only its brick plus ghost layers, so its memory is about its
brick.  The driver keeps the kd-tree, the bricks (one per time step in use,
with their macrocell grids), the scratch buffers and the telemetry from frame
to frame.  With ``in_flight=2`` the brick of frame k+1 renders on a thread
while frame k is composited and delivered (the render releases the GIL; the
compositing waits on the network).  Defaults that depend on the data (the
transfer function's domain) are reduced across all ranks, never taken from
one brick.
"""

from __future__ import annotations

import math
import statistics
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from .. import _native
from ..composite import Scratch, execute, gather, resolve
from ..decompose.kdtree import KdTree, grid_split
from ..errors import SceneError
from ..model.camera import Camera
from ..model.image import Image, Partial
from ..model.orientation import is_identity
from ..model.scene import Scene
from ..model.transfer import TransferFunction
from ..model.volume import Brick, Domain, Volume, grow_box
from ..render import finish, render_scene_partial, resolve_renderer
from ..render.gpu_device import resolve_gpu_device
from ..transport.wire import wire_codec as wire_codec_of
from .base import STOP, Driver, Frame, Piece, Source, ahead_of, pull
from .levels import LevelData
from .rebalance import Balancing, check_balance, move_brick
from .steps import StepData

TAG_PIECE = 31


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


def source_domain(source: Any) -> tuple[tuple[int, int, int], np.dtype, tuple, tuple]:
    if isinstance(source, Volume):
        return source.dims, source.dtype, source.spacing, source.origin
    return tuple(source.dims), np.dtype(source.dtype), tuple(source.spacing), tuple(source.origin)


@dataclass
class _Rendered:
    """One rank's brick rendered for one frame."""

    id: int
    scene: Scene
    tag: Any
    part: Partial
    timeline: Timeline
    read: tuple[float, float]
    balance: dict = field(default_factory=dict)


class SortLastDriver(Driver):
    """One rank's part of a sort-last run (every rank holds one, for the whole run).

    Parameters
    ----------
    comm : a communicator (:mod:`diaphane.transport`)
    source : a :class:`~diaphane.Volume` (each rank takes a view of its brick) or
        a source (each rank reads only its brick, of any time step)
    split : ``"kd"`` (kd-tree, any N) or ``"grid"`` (px·py·pz factorisation)
    weights : per-rank shares of the voxels (e.g. measured speeds)
    renderer : this rank's backend (ranks of one run may differ: a mixed
        CPU/GPU cluster); a dict ``{rank: name}`` gives each rank its own
    strategy, options : the compositing strategy (``auto`` chooses per frame)
        and its options (e.g. ``{"k": 4}`` for radix-k)
    balance : ``"dynamic"`` (the default) moves the kd planes toward equal cost per
        rank before every frame (:mod:`.rebalance`); ``"static"`` keeps them
    balance_cost : what is equalised: ``"time"`` (render seconds, the default) or
        ``"samples"`` (deterministic); ``balance_threshold`` the imbalance a split
        tolerates (0.1)
    in_flight : 2 renders frame k+1 while frame k is composited
    slow : test hook standing in for an unequal machine: ``{rank: factor}`` makes a
        rank's render take ``factor`` times as long (it sleeps the difference)
    sync : a barrier between rendering and compositing, so that the composite
        time measures compositing alone (for benchmarks; frames are faster without)
    wire_codec : how partial images travel while compositing
        (:data:`~diaphane.transport.wire.WIRE_CODECS`: none, lz4, zstd, f16, ...)
    t : the first time step (a one-step file is read when the driver opens)
    memory_budget : bytes of voxels this rank holds at once: its brick is
        rendered out of core, in smaller bricks through a cache
        (:mod:`diaphane.render.bricked`), instead of being read whole (the kd
        planes then stay where they are: dynamic balancing moves whole bricks)
    brick_size : side of those bricks in voxels (default: from the chunks and the budget)
    """

    mode = "sort-last"

    def __init__(self, comm, source: Any, *, split: str = "kd", weights: Sequence[float] | None = None,
                 renderer: str | dict | None = None, gpu_budget: int | None = None, gpu_device: Any = None,
                 threads: int | None = None, strategy: str = "auto", options: dict | None = None,
                 in_flight: int = 1, sync: bool = False,
                 balance: str = "dynamic", balance_cost: str = "time", balance_threshold: float = 0.10,
                 slow: dict[int, float] | None = None,
                 budget: int = 1 << 30, prefetch: bool = True, read_delay: Callable[[int], float] | None = None,
                 t: int = 0, telemetry: Any = None, root: int = 0,
                 value_range: tuple[float, float] | None = None, histogram: Sequence[int] | None = None,
                 wire_codec: str | None = None, memory_budget: int | None = None,
                 brick_size: int | None = None) -> None:
        if not isinstance(source, Volume) and not hasattr(source, "read_brick"):
            raise SceneError(f"sort-last splits a voxel grid into bricks; {type(source).__name__} data renders "
                             "in one process or sort-first")
        self.source, self.split = source, split
        self.dims, self.dtype, self.spacing, self.origin = source_domain(source)
        self.direction = getattr(source, "direction", None)
        if isinstance(renderer, dict):  # per rank, e.g. {0: "gpu"}: a mixed cluster
            renderer = renderer.get(comm.rank, "cpu")
        #: this rank's backend (None: the scene's)
        self.renderer = None if renderer is None else resolve_renderer(renderer)
        self.gpu_budget, self.threads = gpu_budget, threads
        self.gpu_device = resolve_gpu_device(gpu_device, comm)
        self.strategy, self.options = strategy, dict(options or {})
        self._plan_cache: tuple | None = None  # (its inputs, this rank's last plan)
        self.in_flight, self.sync = max(1, int(in_flight)), bool(sync)
        self.wire_codec = wire_codec_of(wire_codec).name
        self.weights = None if weights is None else list(weights)
        self.comm = comm
        self.tree = self._tree(self.weights)
        self._budget, self._prefetch, self._read_delay = budget, prefetch, read_delay
        self._preint_step: float | None = None  # the largest pre-integrated step the ghosts serve
        self._memory_budget, self._brick_size = memory_budget, brick_size
        self._open_data()
        self.read_seconds = self.read_wait = 0.0
        if self.pyramid.ooc is None and not isinstance(source, Volume) and getattr(source, "n_steps", 1) == 1:
            self._brick_at(t)  # read it now, as a rank's run starts
        n_steps = 1 if isinstance(source, Volume) else int(getattr(source, "n_steps", 1))
        if value_range is None:
            value_range = self._global_range(t)
        if histogram is None:
            histogram = self._global_histogram(t, value_range)
        super().__init__(comm, Domain(self.dims, self.spacing, self.origin, value_range,
                                      getattr(source, "name", None) or getattr(source, "path", None), n_steps,
                                      self.direction, histogram, getattr(source, "modality", None)),
                         telemetry=telemetry, root=root)
        self.scratch = Scratch()
        self.frame_count = 0
        self._pool: ThreadPoolExecutor | None = None
        self.balance = check_balance(balance)
        self.balance_cost = balance_cost
        self.slowdown = float((slow or {}).get(comm.rank, 1.0))
        if self.balance == "dynamic" and split != "kd":
            raise SceneError("dynamic balancing moves kd-tree planes: use split='kd' or balance='static'")
        self.balancing = Balancing(self, balance_cost, balance_threshold) \
            if self.balance == "dynamic" and comm.size > 1 and self.pyramid.ooc is None else None

    # -- the decomposition and the data ------------------------------------------------
    def _tree(self, weights) -> KdTree:
        if self.split == "kd":
            return KdTree(self.dims, self.comm.size, weights, self.spacing)
        if self.split == "grid":
            if weights is not None:
                raise SceneError("weights apply to the kd-tree split only")
            return grid_split(self.dims, self.comm.size, self.spacing)
        raise SceneError(f"unknown split {self.split!r} (kd, grid)")

    def _open_data(self) -> None:
        self.owned = self.tree.leaves[self.comm.rank]
        self.stored = grow_box(self.owned, self.dims, shading=True, preintegrate_step=self._preint_step)
        self._brick: Brick | None = None
        old = getattr(self, "pyramid", None)
        if old is not None:
            old.close()
        #: every level of the data, split for the ranks (out of core with a memory budget)
        self.pyramid = LevelData(self.source, n=self.comm.size, rank=self.comm.rank, split=self.split,
                                 weights=self.weights, memory_budget=self._memory_budget, brick=self._brick_size,
                                 trees={0: self.tree})
        self.data = None if isinstance(self.source, Volume) or self.pyramid.ooc is not None else StepData(
            self.source, self.stored, budget=self._budget, prefetch=self._prefetch, read_delay=self._read_delay)

    def _brick_at(self, t: int) -> Brick:
        """This rank's brick of time step ``t`` (its macrocells kept while it is in use)."""
        if self.data is None:  # a view of an in-memory volume
            if self._brick is None:
                self._brick = Brick.of(self.source, self.owned, shading=True, preintegrate_step=self._preint_step)
            return self._brick
        fresh = self.data.current is None or self.data.current[0] != t
        b = self.data.hold(t, self._wrap)
        self.read_seconds, self.read_wait = self.data.last_read if fresh else (0.0, 0.0)
        return b

    def _fit_ghosts(self, scene: Scene) -> None:
        """Store more ghost planes when a pre-integrated frame needs them (⌈step⌉ + 1, DESIGN §6)."""
        if not scene.preintegrated:
            return
        need = grow_box(self.owned, self.dims, shading=True, preintegrate_step=scene.step)
        if all(s0 <= n0 and n1 <= s1 for (s0, s1), (n0, n1) in zip(self.stored, need)):
            return
        self._preint_step = max(scene.step, self._preint_step or 0.0)
        if self.data is not None:
            self.data.close()
        self._open_data()

    def _wrap(self, arr, t: int) -> Brick:
        return Brick(arr, self.stored, self.owned, self.dims, self.spacing, self.origin, self.direction)

    def _global_range(self, t: int) -> tuple[float, float]:
        """Finite min/max over the whole volume (all steps of a series), the same on every rank."""
        if not isinstance(self.source, Volume) and getattr(self.source, "n_steps", 1) > 1 \
                and hasattr(self.source, "value_range"):
            vr = self.source.value_range() if self.comm.rank == 0 else None
            return tuple(self.comm.bcast(vr, 0))
        if self.pyramid.ooc is not None:
            lo, hi = self.pyramid.value_range(t)
        else:
            lo, hi, _ = self._brick_at(t).native().value_range()
        ranges = self.comm.allgather((lo, hi))
        los = [a for a, _ in ranges if math.isfinite(a)]
        his = [b for _, b in ranges if math.isfinite(b)]
        return (min(los), max(his)) if los else (math.nan, math.nan)

    def _global_histogram(self, t: int, value_range) -> np.ndarray:
        """The whole volume's histogram over ``value_range`` for the data-aware default,
        the same on every rank: each rank counts the voxels it owns and the counts are
        summed (a series: rank 0 samples it, like its value range)."""
        from ..model.defaults import HIST_BINS
        if not isinstance(self.source, Volume) and getattr(self.source, "n_steps", 1) > 1 \
                and hasattr(self.source, "histogram"):
            h = self.source.histogram(HIST_BINS, value_range) if self.comm.rank == 0 else None
            return np.asarray(self.comm.bcast(h, 0))
        if self.pyramid.ooc is not None:
            lo, hi = value_range
            own = self.pyramid.histogram(lo, hi if hi > lo else lo + 1.0, HIST_BINS, t) \
                if math.isfinite(lo) and math.isfinite(hi) else np.zeros(HIST_BINS, np.int64)
        else:
            own = self._owned_histogram(HIST_BINS, value_range, self._brick_at(t))
        return np.sum(self.comm.allgather(np.asarray(own, np.int64)), axis=0)

    def _owned_histogram(self, bins: int, value_range, brick: Brick) -> np.ndarray:
        """Counts of the finite voxels this rank owns (not its ghosts) over ``value_range``."""
        lo, hi = value_range
        if not (math.isfinite(lo) and math.isfinite(hi)):
            return np.zeros(bins, np.int64)
        hi = hi if hi > lo else lo + 1.0
        (x0, x1), (y0, y1), (z0, z1) = ((o0 - s0, o1 - s0) for (o0, o1), (s0, _) in zip(self.owned, self.stored))
        own = brick.array[z0:z1, y0:y1, x0:x1]
        if min(own.shape) >= 2:  # the parallel counter needs a cell on every axis
            handle = _native.VolumeHandle(own, self.spacing, self.origin)
            return np.asarray(handle.histogram(lo, hi, bins), np.int64)
        own = np.asarray(own)
        return np.histogram(own[np.isfinite(own)] if own.dtype.kind == "f" else own, bins, (lo, hi))[0]

    @property
    def brick(self) -> Brick:
        """This rank's brick of the most recent time step."""
        if self.data is not None and self.data.current is not None:
            return self.data.current[1]
        return self._brick_at(0)

    def value_range(self) -> tuple[float, float]:
        return self.domain.value_range

    def histogram(self, bins: int):
        """The whole volume's histogram: every rank counts the voxels it owns."""
        lo, hi = self.domain.value_range
        if self.pyramid.ooc is not None:
            counts = self.pyramid.histogram(lo, hi if hi > lo else lo + 1.0, bins) if math.isfinite(lo) \
                else np.zeros(bins, np.int64)
        else:
            counts = self._owned_histogram(bins, self.domain.value_range, self.brick)
        total = np.sum(self.comm.allgather(counts), axis=0)
        return total if self.comm.rank == self.root else None

    def default_tf(self) -> TransferFunction:
        return TransferFunction.default_for(self.domain)

    def rebalance(self, frames: int = 3) -> list[float]:
        """Give faster ranks larger bricks: weights in proportion to each rank's
        measured speed (voxels of its brick per second of rendering, median of
        the last ``frames`` frames), a new kd-tree, and each rank reads its new
        brick.  Every rank calls this together; returns the weights."""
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
        if self.split != "kd":
            raise SceneError("rebalancing needs the kd-tree split")
        self.weights = [x / total for x in w]
        self.tree = self._tree(self.weights)
        if self.data is not None:
            self.data.close()
        self._open_data()
        return self.weights

    # -- frames ---------------------------------------------------------------------------
    def run(self, source: Source | None, deliver, *, encode=None, follow: bool) -> None:
        comm = self.comm
        pending: _Rendered | None = None
        while True:
            if follow:
                msg = None
                if comm.rank == self.root:
                    s = pull(source, 0.0 if pending is not None else 0.05)
                    msg = ("stop",) if s is STOP else (s, source.tag(s), ahead_of(source)) if s is not None else None
                msg = comm.bcast(msg, self.root)
                s = None if msg is None else STOP if msg == ("stop",) else msg[0]
                tag, ahead = (msg[1], msg[2]) if isinstance(s, Scene) else (None, [])
            else:
                s = source.next()
                tag = source.tag(s) if isinstance(s, Scene) else None
                ahead = ahead_of(source)
                self.agree(s if isinstance(s, Scene) else None)
            nxt = None
            if isinstance(s, Scene):
                if self.data is not None and self.n_steps > 1:
                    self.data.plan([s.time_step] + ahead)
                s = self.resolve(s)
                fid = self.next_id()
                # the planes follow the cost of level 0; a coarser level keeps its own split
                note = self.balancing.before(s, fid) if self.balancing is not None and not s.level else {}
                nxt = self._submit(s, tag, fid, note)
            if pending is not None:
                self._finish(pending, deliver, encode)
                pending = None
            if nxt is not None:
                if self.in_flight > 1:
                    pending = nxt
                else:
                    self._finish(nxt, deliver, encode)
            elif s is STOP:
                return

    def agree(self, scene: Scene | None, extra: dict | None = None) -> None:
        strat = "stop" if scene is None else resolve(self.strategy, self.comm.size, scene.width * scene.height).name
        super().agree(scene, {"strategy": strat, "root": self.root, "options": self.options,
                              "wire_codec": self.wire_codec})

    def _submit(self, scene: Scene, tag: Any, fid: int, note: dict) -> _Rendered:
        if self.in_flight > 1:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(1, thread_name_prefix="brick-render")
            fut = self._pool.submit(self._render, scene)
            return _Rendered(fid, scene, tag, fut, None, (0.0, 0.0), note)  # type: ignore[arg-type]
        part, tl, read = self._render(scene)
        return _Rendered(fid, scene, tag, part, tl, read, note)

    def _move_to(self, tree: KdTree, t: int) -> int:
        """Take this rank's brick of ``tree`` (dynamic balancing); the bytes read."""
        if self._pool is not None:  # a frame still rendering on the thread holds the old brick
            self._pool.submit(lambda: None).result()
        return move_brick(self, tree, t)

    def _render(self, scene: Scene) -> tuple[Partial, Timeline, float]:
        tl = Timeline()
        self.read_seconds = self.read_wait = 0.0
        leveled = self.pyramid.ooc is not None or scene.level > 0
        with tl.stage("read"):
            if leveled:
                self.pyramid.levels.check(scene.level)
                self.pyramid.drop(scene.time_step)
                brick = self.pyramid.brick(scene.level, scene.time_step) if self.pyramid.ooc is None else None
            else:
                self._fit_ghosts(scene)
                brick = self._brick_at(scene.time_step)
        read = (self.read_seconds, self.read_wait)
        with tl.stage("render"):
            if brick is not None:
                lo, hi = brick.bounds
                origin = brick.origin
            else:
                lo, hi = self._level_bounds(scene.level)
                origin = self.pyramid.origin(scene.level)
            rect = _native.box_rect(scene.camera.native(), scene.width, scene.height, lo, hi,
                                    None if is_identity(self.direction) else self.direction, origin)
            if rect[2] > rect[0] and rect[3] > rect[1]:
                t0 = time.perf_counter()
                options = dict(threads=self.threads, renderer=self.renderer, gpu_budget=self.gpu_budget,
                               gpu_device=self.gpu_device)
                part = self.pyramid.partial(scene, rect=rect, **options) if leveled else \
                    render_scene_partial(brick, scene, rect=rect, **options)
                if self.slowdown > 1.0:
                    time.sleep((self.slowdown - 1.0) * (time.perf_counter() - t0))
            else:
                info = scene.method_info
                part = Partial(info["name"], info["partial"], (0, 0, 0, 0), scene.size, None,
                               stats={"samples": 0, "seconds": 0.0})
        return part, tl, read

    def _plan(self, strat, rects, order, size):
        """This rank's part of ``strat``'s plan, the last one again while its inputs
        repeat (a still view, a time series under a fixed camera): a plan is a pure
        function of the rectangles, the order, the size, the root, the rank and the
        options, and at thousands of ranks its build is most of a small frame's
        compositing (12 ms of radix-k's 22 at N = 4096, 1024², docs/simulation.md)."""
        key = (strat.name, tuple(map(tuple, rects)), tuple(order), tuple(size), self.root, self.comm.rank,
               repr(sorted(self.options.items())))
        if self._plan_cache is not None and self._plan_cache[0] == key:
            return self._plan_cache[1]
        plan = strat.plan(rects, order, size, root=self.root, rank=self.comm.rank, **self.options)
        self._plan_cache = (key, plan)
        return plan

    def _finish(self, r: _Rendered, deliver, encode) -> None:
        """Composite one rendered frame and hand it to the display side."""
        if r.timeline is None:  # rendered on the thread
            r.part, r.timeline, r.read = r.part.result()
        comm, scene, part, tl = self.comm, r.scene, r.part, r.timeline
        c0 = comm.counters.snapshot()
        if self.sync:
            with tl.stage("wait"):
                comm.barrier()
        size = scene.size
        with tl.stage("composite"):
            rects = [g if g is not None else (0, 0, 0, 0) for g in comm.allgather(part.bbox)]
            # level 0 is split by the driver's own tree (the one dynamic balancing moves)
            tree = self.tree if not scene.level else self.pyramid.tree(scene.level)
            order = tree.visibility_order(scene.camera, self.pyramid.origin(scene.level), self.direction)
            if encode is None:
                strat = resolve(self.strategy, comm.size, scene.width * scene.height)
                # this rank's part of the plan: its cost grows with N, not with every rank's messages
                plan = self._plan(strat, rects, order, size)
            else:
                # strips of the whole image, 16-row aligned, one per rank: each rank's piece
                # of the final image is a band it can compress alone (JPEG MCUs never straddle)
                strat = resolve("direct-send", comm.size, scene.width * scene.height)
                plan = strat.plan(rects, order, size, align=16, full=True, rank=comm.rank)
            piece = execute(comm, plan, part, self.scratch, self.wire_codec)
        cc = comm.counters.snapshot()
        image, pieces, enc_s = None, None, 0.0
        if encode is None:
            with tl.stage("gather"):
                final = gather(comm, plan, piece, scene.method, self.root, self.scratch, self.wire_codec)
            if comm.rank == self.root:
                with tl.stage("finish"):
                    image = finish(final, scene.transfer_function)
        else:
            with tl.stage("encode"):
                mine = None
                if piece is not None:
                    mine = finish(piece, scene.transfer_function)
                    data = encode(mine, scene, r.tag)
                else:
                    data = b""
            enc_s = tl.seconds("encode")
            with tl.stage("gather"):
                pieces = self._gather_pieces(plan, data, enc_s)
        c1 = comm.counters.snapshot()
        record = {
            "frame": r.id, "mode": self.mode, "rank": comm.rank, "ranks": comm.size, "time_step": scene.time_step,
            "strategy": strat.name, "wire_codec": self.wire_codec, "read": r.read[0], "read_wait": r.read[1], "render": tl.seconds("render"),
            "composite": tl.seconds("composite"), "sync": tl.seconds("wait"), "gather": tl.seconds("gather"),
            "encode": enc_s, "wait": c1["wait_seconds"] - c0["wait_seconds"], "total": time.perf_counter() - tl.t0,
            "bytes_sent": c1["bytes_sent"] - c0["bytes_sent"], "bytes_recv": c1["bytes_recv"] - c0["bytes_recv"],
            "messages": c1["messages_sent"] - c0["messages_sent"],
            # of which the compositing itself (before the pieces are gathered)
            "composite_bytes_sent": cc["bytes_sent"] - c0["bytes_sent"],
            "composite_bytes_recv": cc["bytes_recv"] - c0["bytes_recv"],
            "samples": int((part.stats or {}).get("samples", 0)), "active_pixels": part.active_pixels,
            "rounds": len(plan.rounds), "timeline": list(tl.events), "width": scene.width, "height": scene.height,
            "renderer": (part.stats or {}).get("renderer", self.renderer or scene.renderer),
            "brick": [list(b) for b in self.owned],
            "balance": self.balance, **r.balance,
            "built_macrocells": bool((part.stats or {}).get("built_macrocells", False)),
            "classified": bool((part.stats or {}).get("classified", False)),
            "brick_voxels": int(np.prod([hi - lo for lo, hi in self.owned])),
        }
        self.records.append(record)
        self.frame_count += 1
        if self.balancing is not None:
            self.balancing.after(record)
        everyone = comm.allgather(record)
        by = {"time": [rec["render"] for rec in everyone], "samples": [float(rec["samples"]) for rec in everyone]}
        imb = {k: (max(v) / (sum(v) / len(v)) if sum(v) > 0 else 1.0) for k, v in by.items()}
        cost = self.balance_cost
        for rec in [record] + everyone:  # under MPI the gathered ones are copies
            rec.update(imbalance=imb[cost], imbalance_time=imb["time"], imbalance_samples=imb["samples"])
        if comm.rank == self.root:
            if image is not None:
                image.stats.update({"sort_last": record, "strategy": strat.name, "ranks": comm.size})
            self.emit(Frame(r.id, scene, image=image, pieces=pieces, records=everyone, tag=r.tag), deliver)

    def _gather_pieces(self, plan, data: bytes, enc_s: float) -> list[Piece] | None:
        """Every rank's encoded piece to the display rank (metadata by allgather, bytes point to point)."""
        comm = self.comm
        prect = plan.pieces.get(comm.rank, (0, 0, 0, 0))
        meta = comm.allgather((tuple(prect), len(data), enc_s))
        if comm.rank != self.root:
            if data:
                comm.isend(np.frombuffer(data, np.uint8), self.root, TAG_PIECE).wait()
            return None
        out = []
        for r, (pr, n, secs) in enumerate(meta):
            if n == 0 or pr[2] <= pr[0] or pr[3] <= pr[1]:
                continue
            if r == comm.rank:
                pdata = data
            else:
                buf = np.empty(n, np.uint8)
                comm.irecv(buf, r, TAG_PIECE).wait()
                pdata = buf.tobytes()
            out.append(Piece(tuple(pr), pdata, secs))
        return out

    def _level_bounds(self, k: int):
        """World box of this rank's owned region of level ``k``."""
        d = self.pyramid.data(k)
        owned = self.pyramid.owned(k)
        lo = tuple(o + b[0] * s for o, b, s in zip(d.origin, owned, d.spacing))
        hi = tuple(o + min(b[1], n - 1) * s for o, b, s, n in zip(d.origin, owned, d.spacing, d.dims))
        return lo, hi

    @property
    def level_count(self) -> int:
        return self.pyramid.count

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        if self.data is not None:
            self.data.close()
        self.pyramid.close()
        super().close()

    # -- the keyword form (one frame) ------------------------------------------------------
    def render(self, camera: Camera | None, tf: TransferFunction | None, width: int, height: int, *,
               strategy: str | None = None, root: int | None = None, threads: int | None = None,
               options: dict | None = None, sync: bool | None = None, t: int | None = None,
               **settings: Any) -> Image | None:
        """Render one frame (every rank together); the image on ``root``, None elsewhere.

        ``settings`` are :class:`~diaphane.Scene` fields (method, step, shading, ...).
        """
        if strategy is not None:
            self.strategy = strategy
        if options is not None:
            self.options = dict(options)
        if root is not None:
            self.root = root
        if threads is not None:
            self.threads = threads
        if sync is not None:
            self.sync = bool(sync)
        scene = Scene(camera, tf, width, height, time_step=t or 0, **settings)
        return self.frame(scene)


class SortLastRenderer(SortLastDriver):
    """The name the sort-last driver had before there were drivers (public); its
    planes stay where they are unless ``balance="dynamic"`` is asked for."""

    def __init__(self, comm, source: Any, *, balance: str = "static", **options: Any) -> None:
        super().__init__(comm, source, balance=balance, **options)


def render_sort_last(comm, source: Any, camera: Camera | None, tf: TransferFunction | None, width: int,
                     height: int, **kwargs: Any) -> Image | None:
    """One sort-last frame (see :class:`SortLastDriver`); the image on the display rank."""
    keys = ("split", "weights", "renderer", "gpu_budget", "gpu_device")
    opts = {k: kwargs.pop(k) for k in keys if k in kwargs}
    t = kwargs.pop("t", 0)
    with SortLastRenderer(comm, source, t=t, **opts) as r:
        return r.render(camera, tf, width, height, t=t, **kwargs)


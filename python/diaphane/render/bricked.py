"""Out-of-core rendering: a box of a chunked source rendered brick by brick
through a cache that never holds more than a memory budget.

The box (the whole grid on one process, a rank's brick in sort-last) is cut
into a grid of bricks aligned with the storage chunks.  Per frame the bricks
are visited in visibility order (a kd-tree over the brick grid); each is
rendered into its screen rectangle with its ghost layers, exactly as a rank
of a sort-last run renders its brick, and blended into the frame's partial
image in that order — so the image is the in-core image to rounding
(DESIGN §2: ownership by position; with early termination off, since a brick
does not know the opacity in front of it).

The cache is an LRU over bricks, their bytes reserved against the budget
before they are read; a reader thread reads the next bricks of the order
while the current one renders.  Frames alternate between front-to-back and
back-to-front traversal (``over`` either way), so the bricks the previous
frame touched last — the ones still cached — are the first ones needed: each
brick is read (and its chunks decompressed) at most once per frame, and not
at all when the cache holds it.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from types import SimpleNamespace
from typing import Any, Sequence

import numpy as np

from ..decompose.kdtree import _GridTree
from ..errors import SceneError
from ..model import orientation
from ..model.image import Partial
from ..model.scene import Scene
from ..model.volume import Brick, Volume, grow_box

Box = tuple[tuple[int, int], tuple[int, int], tuple[int, int]]

#: a brick takes at most this fraction of the budget (the cache holds several)
BRICK_SHARE = 1 / 8


def source_chunks(source: Any) -> tuple[int, int, int] | None:
    """The storage chunk shape (x, y, z) of a chunked source (Zarr, HDF5), or None."""
    node = None
    cache = getattr(source, "_cache", None)
    if isinstance(cache, dict):
        node = cache.get("node")
    if node is None and hasattr(source, "_node"):
        node = source._node()
    chunks = getattr(node, "chunks", None)
    if chunks is None and getattr(source, "format", None) == "hdf5":
        from .._optional import require
        h5py = require("h5py")
        with h5py.File(source.path, "r") as f:
            chunks = f[source.dataset].chunks
    if not chunks:
        return None
    return tuple(int(c) for c in chunks[-3:][::-1])  # type: ignore[return-value]


def brick_cuts(box: Box, dims: Sequence[int], itemsize: int, budget: int,
               chunks: Sequence[int] | None = None, brick: int | None = None) -> list[list[int]]:
    """Plane indices cutting ``box`` into bricks, per axis: multiples of the chunk
    shape (so a brick decompresses whole chunks), as large as fit
    :data:`BRICK_SHARE` of ``budget`` with their ghost layers (or ``brick``
    voxels per side)."""
    chunks = tuple(chunks or (8, 8, 8))  # no chunks (memory, a raw file): any multiple of 8 planes
    ext = [hi - lo for lo, hi in box]
    if brick is not None:
        sides = [max(2, int(brick))] * 3
    else:
        limit = max(1, int(budget * BRICK_SHARE))
        m = 1
        while True:
            nxt = [min(e, c * (m + 1)) for e, c in zip(ext, chunks)]
            if math.prod(s + 3 for s in nxt) * itemsize > limit or nxt == [min(e, c * m) for e, c in zip(ext, chunks)]:
                break
            m += 1
        sides = [min(e, c * m) for e, c in zip(ext, chunks)]
    cuts = []
    for (lo, hi), side, c in zip(box, sides, chunks):
        # planes on chunk boundaries of the whole grid, ``side`` apart
        first = ((lo // c) + max(1, side // c)) * c if brick is None else lo + side
        inner = list(range(first, hi, side)) if first < hi else []
        cuts.append([lo] + [p for p in inner if lo < p < hi] + [hi])
    return cuts


class _CutTree(_GridTree):
    """A kd-tree over a brick grid with the given cut planes (relative to the box)."""

    def __init__(self, dims: Sequence[int], cuts: Sequence[Sequence[int]], spacing: Sequence[float]) -> None:
        self.factors = tuple(len(c) - 1 for c in cuts)
        self.cuts = [np.asarray(c, int) for c in cuts]
        super(_GridTree, self).__init__(dims, math.prod(self.factors), None, spacing)


class BrickGrid:
    """The bricks of ``box`` of one source (one level of the data): owned and stored boxes."""

    def __init__(self, source: Any, box: Box | None, budget: int, brick: int | None = None,
                 shading: bool = True, preintegrate_step: float | None = None) -> None:
        self.source = source
        self.dims = tuple(int(d) for d in source.dims)
        self.box: Box = tuple((0, d) for d in self.dims) if box is None else \
            tuple((int(a), int(b)) for a, b in box)  # type: ignore[assignment]
        self.spacing = tuple(float(s) for s in source.spacing)
        self.origin = tuple(float(o) for o in source.origin)
        self.opacity_unit = getattr(source, "opacity_unit", None)
        self.direction = getattr(source, "direction", None)
        itemsize = np.dtype(source.dtype).itemsize
        chunks = None if isinstance(source, Volume) else source_chunks(source)
        cuts = brick_cuts(self.box, self.dims, itemsize, budget, chunks, brick)
        rel = [[c - lo for c in axis] for axis, (lo, _) in zip(cuts, self.box)]
        ext = [hi - lo for lo, hi in self.box]
        self.tree = _CutTree(ext, rel, self.spacing)
        lo3 = [lo for lo, _ in self.box]
        self.owned: list[Box] = [tuple((a + o, b + o) for (a, b), o in zip(leaf, lo3))  # type: ignore[misc]
                                 for leaf in self.tree.leaves]
        self.stored: list[Box] = [grow_box(b, self.dims, shading, preintegrate_step) for b in self.owned]
        self.nbytes = [math.prod(hi - lo for lo, hi in s) * itemsize for s in self.stored]
        self.owned_nbytes = [math.prod(hi - lo for lo, hi in b) * itemsize for b in self.owned]
        self.tree_origin = tuple(o + lo * s for o, lo, s in zip(self.origin, lo3, self.spacing))
        self.dtype = np.dtype(source.dtype)
        self.cuts = cuts
        self._index = {tuple(a for a, _ in b): i for i, b in enumerate(self.owned)}

    def __len__(self) -> int:
        return len(self.owned)

    def order(self, camera) -> list[int]:
        """The bricks front to back.  An oriented source's bricks are boxes of its
        index frame: the eye and view direction are moved into that frame
        (about the volume's origin) before the tree is walked."""
        if orientation.is_identity(self.direction):
            return self.tree.visibility_order(camera, self.tree_origin)
        moved = SimpleNamespace(
            position=tuple(orientation.to_index_frame(camera.position, self.origin, self.direction)),
            direction=tuple(orientation.vector_to_index_frame(camera.direction, self.direction)),
            orthographic=camera.orthographic)
        return self.tree.visibility_order(moved, self.tree_origin)

    def rect(self, camera, width: int, height: int, i: int) -> tuple[int, int, int, int]:
        """The pixels brick ``i``'s owned box may cover (in its index frame,
        placed by the source's direction)."""
        from .. import _native
        direction = None if orientation.is_identity(self.direction) else orientation.matrix(self.direction).tolist()
        return _native.box_rect(camera.native(), width, height, *self.bounds(i), direction, self.origin)

    def pieces(self, box: Box) -> list[tuple[int | None, Box]]:
        """``box`` cut along the brick grid: ``(brick, part)`` for the parts inside
        this grid's box, ``(None, part)`` for those outside it."""
        per_axis = []
        for (a, b), cuts, (lo, hi) in zip(box, self.cuts, self.box):
            segs = []
            edges = sorted({a, b, *[c for c in cuts if a < c < b], *[v for v in (lo, hi) if a < v < b]})
            for s0, s1 in zip(edges, edges[1:]):
                start = max((c for c in cuts[:-1] if c <= s0), default=None) if lo <= s0 < hi else None
                segs.append((start, (s0, s1)))
            per_axis.append(segs)
        out = []
        for sx, rx in per_axis[0]:
            for sy, ry in per_axis[1]:
                for sz, rz in per_axis[2]:
                    inside = None not in (sx, sy, sz)
                    out.append((self._index[(sx, sy, sz)] if inside else None, (rx, ry, rz)))
        return out

    def bounds(self, i: int):
        lo = tuple(o + b[0] * s for o, b, s in zip(self.origin, self.owned[i], self.spacing))
        hi = tuple(o + min(b[1], n - 1) * s for o, b, s, n in zip(self.origin, self.owned[i], self.spacing, self.dims))
        return lo, hi


class BrickCache:
    """Bricks of one or more :class:`BrickGrid` (levels) in memory, at most
    ``budget`` bytes of voxels (with ghost layers) at any time, least recently
    used first out.  Counts the reads: ``stats["reads"]`` and, per frame,
    ``frame_reads``."""

    def __init__(self, budget: int, *, prefetch: int = 2) -> None:
        self.budget = int(budget)
        if self.budget <= 0:
            raise SceneError(f"memory budget must be positive, got {budget!r} bytes")
        self.prefetch = max(0, int(prefetch))
        self.lru: OrderedDict[tuple, Brick] = OrderedDict()
        self.sizes: dict[tuple, int] = {}
        self.pins: dict[tuple, int] = {}
        self.loading: set[tuple] = set()
        #: bricks read ahead and pinned until the frame takes them
        self.ahead: set[tuple] = set()
        self.used = 0
        self.peak = 0
        self.cond = threading.Condition()
        self.stats = {"reads": 0, "read_seconds": 0.0, "bytes_read": 0, "evictions": 0}
        self.frame_reads: list[tuple] = []
        self.error: BaseException | None = None
        self.position = 0
        self._reader: threading.Thread | None = None
        self._stop = False

    # -- memory (call with the lock held) ----------------------------------------------
    def _evictable(self) -> int:
        return sum(self.sizes[k] for k in self.lru if not self.pins.get(k))

    def _reserve(self, n: int, key: tuple, frame: bool) -> None:
        """Make room for ``n`` bytes of brick ``key``, evicting the least recently
        used unpinned bricks.  The frame's own brick (``frame``) comes before the
        reader's: when nothing else can go, a brick read ahead and not yet taken
        is dropped (the frame reads it again when it gets there), so the reader
        can never hold the room the frame waits for."""
        if n > self.budget:
            raise SceneError(f"one brick with its ghost layers, as it is read, ({n} bytes) exceeds the memory budget of "
                             f"{self.budget} bytes; give a larger budget")
        while self.used + n > self.budget:
            victim = next((k for k in self.lru if not self.pins.get(k)), None)
            if victim is None and frame:
                victim = next((k for k in reversed(self.lru) if k in self.ahead and self.pins.get(k) == 1), None)
                if victim is not None:
                    self.ahead.discard(victim)
                    self.pins.pop(victim, None)
                    self.stats["dropped_ahead"] = self.stats.get("dropped_ahead", 0) + 1
            if victim is None:
                if frame and not (self.loading - {key}):
                    # nothing is being read that could free room: waiting would never end
                    raise SceneError(f"the memory budget of {self.budget} bytes cannot hold the bricks in use "
                                     f"({self.used} bytes) and the next one as it is read ({n} bytes); give a "
                                     f"larger budget")
                self.cond.wait(0.05)  # every cached brick is in use: wait for one to be released
                continue
            del self.lru[victim]
            self.used -= self.sizes.pop(victim)
            self.stats["evictions"] += 1
        self.used += n
        self.peak = max(self.peak, self.used)

    def _start(self, key: tuple, n: int, frame: bool = True) -> None:
        self.loading.add(key)
        self.sizes[key] = n
        try:
            self._reserve(n, key, frame)
        except BaseException:
            self.loading.discard(key)
            self.sizes.pop(key, None)
            raise

    def _abandon(self, key: tuple) -> None:
        self.loading.discard(key)
        self.ahead.discard(key)
        self.pins.pop(key, None)
        self.used -= self.sizes.pop(key, 0)
        self.cond.notify_all()

    # -- reading --------------------------------------------------------------------
    def _load(self, grid: BrickGrid, key: tuple) -> None:
        """Read brick ``key`` (its bytes, and its owned box's while it is read,
        already reserved), without the lock.  The owned box is read from the
        source (its own chunks only, where the grid follows the chunks); the
        ghost layers are copied from neighbour bricks in the cache, and read only
        where the neighbour is not there — so a chunk is not decompressed again
        for the ghost layers of the bricks around it."""
        level, t, i = key
        t0 = time.perf_counter()
        stored = grid.stored[i]
        if isinstance(grid.source, Volume):
            (x0, x1), (y0, y1), (z0, z1) = stored
            arr = grid.source.array[z0:z1, y0:y1, x0:x1]
        else:
            arr = np.empty(tuple(hi - lo for lo, hi in stored)[::-1], grid.dtype)

            def put(box, data):
                (x0, x1), (y0, y1), (z0, z1) = ((a - s0, b - s0) for (a, b), (s0, _) in zip(box, stored))
                arr[z0:z1, y0:y1, x0:x1] = data

            put(grid.owned[i], grid.source.read_brick(grid.owned[i], t))
            for j, part in grid.pieces(stored):
                if j == i:
                    continue
                with self.cond:
                    nb = self.lru.get((level, t, j)) if j is not None else None
                if nb is not None:
                    (x0, x1), (y0, y1), (z0, z1) = ((a - s0, b - s0) for (a, b), (s0, _) in zip(part, nb.stored))
                    put(part, nb.array[z0:z1, y0:y1, x0:x1])
                else:
                    put(part, grid.source.read_brick(part, t))
        brick = Brick(arr, grid.stored[i], grid.owned[i], grid.dims, grid.spacing, grid.origin, grid.direction,
                      grid.opacity_unit)
        with self.cond:
            self.stats["reads"] += 1
            self.stats["read_seconds"] += time.perf_counter() - t0
            self.stats["bytes_read"] += grid.nbytes[i]
            self.frame_reads.append(key)
            self.lru[key] = brick
            self.loading.discard(key)
            extra = self.sizes[key] - grid.nbytes[i]  # the owned box's copy while it was read
            self.sizes[key] = grid.nbytes[i]
            self.used -= extra
            self.cond.notify_all()

    def get(self, grid: BrickGrid, key: tuple) -> Brick:
        """The brick ``key = (level, t, i)``, pinned (call :meth:`release`); read
        here unless it is cached or being read ahead."""
        with self.cond:
            while True:
                if self.error is not None:
                    err, self.error = self.error, None
                    raise err
                b = self.lru.get(key)
                if b is not None:
                    self.lru.move_to_end(key)
                    if key in self.ahead:
                        self.ahead.discard(key)  # the read-ahead pin passes to the caller
                    else:
                        self.pins[key] = self.pins.get(key, 0) + 1
                    return b
                if key not in self.loading:
                    break
                self.cond.wait(0.05)
            self._start(key, grid.nbytes[key[2]] + grid.owned_nbytes[key[2]])
            self.pins[key] = 1
        try:
            self._load(grid, key)
        except BaseException:
            with self.cond:
                self._abandon(key)
            raise
        with self.cond:
            return self.lru[key]

    def release(self, key: tuple) -> None:
        with self.cond:
            n = self.pins.get(key, 0) - 1
            if n > 0:
                self.pins[key] = n
            else:
                self.pins.pop(key, None)
            self.cond.notify_all()

    def begin(self, grid: BrickGrid, keys: Sequence[tuple]) -> None:
        """Start a frame that takes ``keys`` in order: a reader thread keeps up to
        ``prefetch`` bricks ahead of the one in use, without evicting a pinned one."""
        self.end()
        self.frame_reads = []
        self.position = 0
        self._stop = False
        if self.prefetch == 0 or len(keys) < 2:
            return

        def run() -> None:
            for idx, key in enumerate(keys):
                if idx == 0:
                    continue  # the frame reads its first brick itself
                n = grid.nbytes[key[2]] + grid.owned_nbytes[key[2]]
                with self.cond:
                    while not self._stop and (idx > self.position + self.prefetch or
                                              (self.position < idx and n > self.budget - self.used + self._evictable())):
                        self.cond.wait(0.05)
                    if self._stop:
                        return
                    if self.position >= idx or key in self.lru or key in self.loading:
                        continue  # the frame got there first
                    try:
                        self._start(key, n, frame=False)
                    except BaseException as exc:  # noqa: BLE001 - re-raised by get()
                        self.error = exc
                        return
                    self.pins[key] = self.pins.get(key, 0) + 1
                    self.ahead.add(key)
                try:
                    self._load(grid, key)
                except BaseException as exc:  # noqa: BLE001 - re-raised by get()
                    with self.cond:
                        self._abandon(key)
                        self.error = exc
                    return

        self._reader = threading.Thread(target=run, name="brick-prefetch", daemon=True)
        self._reader.start()

    def advance(self, position: int) -> None:
        """The frame now uses the brick at ``position`` of its keys."""
        with self.cond:
            self.position = position
            self.cond.notify_all()

    def end(self) -> None:
        """Stop the frame's reader; bricks it read ahead and nobody took are unpinned."""
        if self._reader is not None:
            with self.cond:
                self._stop = True
                self.cond.notify_all()
            self._reader.join()
            self._reader = None
        with self.cond:
            for key in list(self.ahead):
                self.ahead.discard(key)
                self.pins.pop(key, None)
            self.cond.notify_all()

    def clear(self) -> None:
        self.end()
        with self.cond:
            for k in [k for k in self.lru if not self.pins.get(k)]:
                del self.lru[k]
                self.used -= self.sizes.pop(k)


class OutOfCore:
    """What a driver keeps to render its box of a source within ``budget`` bytes:
    the brick grid of every level it renders and one cache for all of them."""

    def __init__(self, budget: int, box: Box | None = None, *, brick: int | None = None, prefetch: int = 2) -> None:
        self.budget, self.box, self.brick = int(budget), box, brick
        self.cache = BrickCache(budget, prefetch=prefetch)
        self.grids: dict[int, BrickGrid] = {}
        self.preintegrate_step: float | None = None
        self.reverse = False
        self.frames = 0

    def grid(self, level: int, source: Any, box: Box | None = None) -> BrickGrid:
        g = self.grids.get(level)
        if g is None:
            g = self.grids[level] = BrickGrid(source, self.box if box is None else box, self.budget, self.brick,
                                              preintegrate_step=self.preintegrate_step)
        return g

    def set_preintegrate_step(self, step: float | None) -> None:
        """Ghost layers for pre-integrating at ``step`` (DESIGN §6): the grids are
        made again and the cached bricks, stored with fewer planes, dropped."""
        if step == self.preintegrate_step:
            return
        self.preintegrate_step = step
        self.grids.clear()
        self.cache.clear()

    def bricks(self, grid: BrickGrid, level: int, t: int, order: Sequence[int]):
        """``(i, brick)`` in ``order``, each pinned while the caller uses it, the
        next ones read ahead."""
        keys = [(level, t, int(i)) for i in order]
        self.cache.begin(grid, keys)
        try:
            for j, key in enumerate(keys):
                self.cache.advance(j)
                b = self.cache.get(grid, key)
                try:
                    yield key[2], b
                finally:
                    self.cache.release(key)
        finally:
            self.cache.end()

    def render(self, grid: BrickGrid, scene: Scene, *, level: int = 0, t: int = 0,
               rect: Sequence[int] | None = None, **options: Any) -> Partial:
        """The partial image of the grid's box for ``scene`` (its camera and transfer
        function set), brick by brick; ``options`` go to the renderer."""
        from ..composite.blend import blend_into, empty_partial
        from .api import render_scene_partial
        info = scene.method_info
        w, h = scene.size
        full = (0, 0, w, h) if rect is None else tuple(int(v) for v in rect)
        order = grid.order(scene.camera)
        if self.reverse:
            order = order[::-1]
        acc = empty_partial(info["name"], scene.size, full)
        samples, t0 = 0, time.perf_counter()
        rects = {}
        for i in order:  # bricks outside the view are not read
            r = grid.rect(scene.camera, w, h, i)
            r = (max(r[0], full[0]), max(r[1], full[1]), min(r[2], full[2]), min(r[3], full[3]))
            if r[2] > r[0] and r[3] > r[1]:
                rects[i] = r
        order = [i for i in order if i in rects]
        for i, brick in self.bricks(grid, level, t, order):
            part = render_scene_partial(brick, scene, rect=rects[i], **options)
            samples += int(part.stats.get("samples", 0))
            if part.bbox is not None:
                blend_into(acc, part, src_in_front=self.reverse)
        self.reverse = not self.reverse
        self.frames += 1
        acc.stats = {"samples": samples, "seconds": time.perf_counter() - t0, "bricks": len(order),
                     "brick_reads": len(self.cache.frame_reads), "cache_peak_bytes": self.cache.peak,
                     "memory_budget": self.budget, "renderer": options.get("renderer") or scene.renderer}
        return acc

    def value_range(self, grid: BrickGrid, level: int = 0, t: int = 0) -> tuple[float, float]:
        """Finite min/max over the grid's box, one brick at a time."""
        los, his = [], []
        for _, b in self.bricks(grid, level, t, range(len(grid))):
            lo, hi, _ = b.native().value_range()
            if math.isfinite(lo):
                los.append(lo)
                his.append(hi)
        return (min(los), max(his)) if los else (math.nan, math.nan)

    def histogram(self, grid: BrickGrid, lo: float, hi: float, bins: int, level: int = 0, t: int = 0) -> np.ndarray:
        """Voxel counts of the owned voxels of the box in ``bins`` bins over [lo, hi]."""
        total = np.zeros(bins, np.int64)
        for i, b in self.bricks(grid, level, t, range(len(grid))):
            (x0, x1), (y0, y1), (z0, z1) = ((o0 - s0, o1 - s0) for (o0, o1), (s0, _) in
                                            zip(grid.owned[i], grid.stored[i]))
            own = np.asarray(b.array[z0:z1, y0:y1, x0:x1])
            if own.dtype.kind == "f":
                own = own[np.isfinite(own)]
            total += np.histogram(own, bins, (lo, hi))[0]
        return total

    def close(self) -> None:
        self.cache.clear()

"""The data a driver renders at every level of its pyramid, in core or out of
core (shared by the single-process and sort-last drivers).

Level 0 is the data the driver was given; level ``k`` is the ``k``-th coarser
level of :func:`~diaphane.io.pyramid.levels_of` (an OME-Zarr store's
datasets, or levels computed from an in-memory volume).  Each level is split
for the ranks by its own kd-tree (the same split rule, over the level's grid),
so the bricks of every level tile it and ownership by position (DESIGN §2)
keeps every level free of seams; parallel == serial at every level.

With a memory budget, this rank's box of each level renders through the
brick cache of :mod:`diaphane.render.bricked` instead of being read whole.
"""

from __future__ import annotations

from typing import Any, Sequence

from ..decompose.kdtree import KdTree, grid_split
from ..errors import SceneError
from ..io.pyramid import levels_of
from ..model.image import Partial
from ..model.scene import Scene
from ..model.volume import Brick, Volume, grow_box
from ..render.bricked import OutOfCore


class LevelData:
    """This rank's share of every level of ``source``.

    Parameters
    ----------
    source : a :class:`~diaphane.Volume` or a source (level 0)
    n, rank : ranks splitting each level, and this one (1, 0: the whole grid)
    split, weights : the kd-tree split of every level (as the driver's)
    memory_budget : bytes of voxels this rank may hold (None: in core)
    brick : side of the out-of-core bricks (None: from the chunks and the budget)
    """

    def __init__(self, source: Any, *, n: int = 1, rank: int = 0, split: str = "kd",
                 weights: Sequence[float] | None = None, memory_budget: int | None = None,
                 brick: int | None = None, trees: dict | None = None) -> None:
        self.source, self.n, self.rank = source, int(n), int(rank)
        self.split, self.weights = split, None if weights is None else list(weights)
        self.levels = levels_of(source)
        self.trees: dict[int, KdTree] = dict(trees or {})
        self.ooc = None if memory_budget is None else OutOfCore(int(memory_budget), brick=brick)
        self._bricks: dict[int, tuple[int, Any]] = {}
        #: the largest pre-integrated step the bricks' ghost layers cover (None: shading ghosts only)
        self.preint_step: float | None = None

    def fit(self, scene: Scene) -> None:
        """Store more ghost planes when a pre-integrated frame needs them
        (⌈step⌉ + 1 on both sides, DESIGN §6): the bricks of every level are made
        again, in core and out of core."""
        if not scene.preintegrated or (self.preint_step is not None and scene.step <= self.preint_step):
            return
        self.preint_step = float(scene.step)
        self._bricks.clear()
        if self.ooc is not None:
            self.ooc.set_preintegrate_step(self.preint_step)

    @property
    def count(self) -> int:
        return self.levels.count

    def data(self, k: int) -> Any:
        """Level ``k``'s data: a :class:`~diaphane.Volume` or a source."""
        return self.levels.get(k)

    def tree(self, k: int) -> KdTree:
        """The kd-tree of level ``k`` (its leaves are the ranks' owned boxes)."""
        t = self.trees.get(k)
        if t is None:
            d = self.data(k)
            try:
                if self.split == "grid":
                    t = grid_split(d.dims, self.n, d.spacing)
                else:
                    t = KdTree(d.dims, self.n, self.weights, d.spacing)
            except Exception as exc:  # too few voxels for the ranks at this level
                raise SceneError(f"level {k} ({tuple(d.dims)} voxels) cannot be split into {self.n} bricks: "
                                 f"{exc}") from None
            self.trees[k] = t
        return t

    def origin(self, k: int) -> tuple:
        return tuple(self.data(k).origin)

    def owned(self, k: int):
        return self.tree(k).leaves[self.rank]

    def brick(self, k: int, t: int = 0) -> Brick:
        """This rank's brick of level ``k``, time step ``t``, in core (kept while it is in use)."""
        got = self._bricks.get(k)
        if got is not None and got[0] == t:
            return got[1]
        d = self.data(k)
        owned = self.owned(k)
        if isinstance(d, Volume):
            b = Brick.of(d, owned, shading=True, preintegrate_step=self.preint_step)
        else:
            stored = grow_box(owned, d.dims, shading=True, preintegrate_step=self.preint_step)
            b = Brick(d.read_brick(stored, t), stored, owned, d.dims, d.spacing, d.origin, d.direction,
                      d.opacity_unit)
        self._bricks[k] = (t, b)
        return b

    def volume(self, k: int, t: int = 0) -> Volume:
        """The whole of level ``k`` at step ``t`` as a :class:`~diaphane.Volume` (one process)."""
        d = self.data(k)
        if isinstance(d, Volume):
            return d
        got = self._bricks.get(k)
        if got is not None and got[0] == t and isinstance(got[1], Volume):
            return got[1]
        v = d.volume(t)
        self._bricks[k] = (t, v)  # type: ignore[assignment]
        return v

    def partial(self, scene: Scene, *, rect: Sequence[int] | None = None, **options: Any) -> Partial:
        """This rank's box of level ``scene.level`` rendered out of core into ``rect``."""
        from ..render.api import render_scene_partial
        k, t = scene.level, scene.time_step
        self.fit(scene)
        if self.ooc is None:
            return render_scene_partial(self.brick(k, t), scene, rect=rect, **options)
        d = self.data(k)
        grid = self.ooc.grid(k, d, self.owned(k))
        return self.ooc.render(grid, scene, level=k, t=t, rect=rect, **options)

    def value_range(self, t: int = 0) -> tuple[float, float]:
        """Finite min/max of this rank's box of level 0, out of core."""
        grid = self.ooc.grid(0, self.data(0), self.owned(0))
        return self.ooc.value_range(grid, 0, t)

    def histogram(self, lo: float, hi: float, bins: int, t: int = 0):
        grid = self.ooc.grid(0, self.data(0), self.owned(0))
        return self.ooc.histogram(grid, lo, hi, bins, 0, t)

    def drop(self, t: int) -> None:
        """Forget in-core bricks of time steps other than ``t``."""
        for k in [k for k, (tt, _) in self._bricks.items() if tt != t]:
            del self._bricks[k]

    def close(self) -> None:
        self._bricks.clear()
        if self.ooc is not None:
            self.ooc.close()

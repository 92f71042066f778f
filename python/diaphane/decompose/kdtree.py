"""Splitting the voxel grid into bricks, and the visibility order of bricks.

A kd-tree splits the grid into N parts for any N: each node splits its box
along its longest world extent at the voxel plane that gives the two children
voxel counts in proportion to their numbers of parts (or to the given weights).
A split at plane ``s`` gives the low child planes ``[lo, s)`` and the high child
``[s, hi)``; the samples each brick takes follow from ownership by position
(DESIGN §2), so no plane is owned twice.

The alternative :func:`grid_split` factorises N = px·py·pz to match the
volume's aspect ratio; it is expressed as a kd-tree too, so visibility order
and compositing treat both alike.

Visibility order: at every split, the child on the eye's side of the split
plane is in front (orthographic: the side the view direction enters first).
This is valid for perspective views with the eye anywhere, inside the volume
included, because a ray crosses each split plane at most once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from ..errors import ShapeError

Box = tuple[tuple[int, int], tuple[int, int], tuple[int, int]]


@dataclass(frozen=True)
class KdNode:
    """A node of the kd-tree: ``box`` (owned planes) and its leaf range ``parts = [a, b)``."""

    box: Box
    parts: tuple[int, int]
    axis: int | None = None
    split: int | None = None
    low: "KdNode | None" = None
    high: "KdNode | None" = None

    @property
    def is_leaf(self) -> bool:
        return self.low is None


def voxels(box: Box) -> int:
    return math.prod(hi - lo for lo, hi in box)


def _with(box: Box, axis: int, lo: int, hi: int) -> Box:
    b = list(box)
    b[axis] = (lo, hi)
    return tuple(b)  # type: ignore[return-value]


class KdTree:
    """A kd-tree of ``n`` leaves over a grid of ``dims`` (x, y, z) voxels.

    Parameters
    ----------
    dims : (nx, ny, nz)
    n : number of parts (any positive integer up to the number of voxels)
    weights : optional per-part shares (e.g. measured speeds); leaf ``i`` gets
        about ``weights[i] / sum(weights)`` of the voxels
    spacing : voxel spacing, so "longest extent" is measured in world units

    Examples
    --------
    >>> t = KdTree((10, 8, 6), 3)
    >>> [voxels(b) for b in t.leaves]
    [160, 160, 160]
    """

    def __init__(self, dims: Sequence[int], n: int, weights: Sequence[float] | None = None,
                 spacing: Sequence[float] = (1.0, 1.0, 1.0)) -> None:
        self.dims = tuple(int(d) for d in dims)
        self.spacing = tuple(float(s) for s in spacing)
        n = int(n)
        if n < 1:
            raise ShapeError(f"number of parts must be >= 1, got {n}")
        if weights is None:
            w = np.ones(n)
        else:
            w = np.asarray(weights, dtype=float)
            if w.shape != (n,) or not np.all(np.isfinite(w)) or np.any(w <= 0):
                raise ShapeError(f"weights must be {n} positive numbers, got {weights!r}")
        if n > math.prod(self.dims):
            raise ShapeError(f"cannot split {self.dims} voxels into {n} parts")
        self.n = n
        self.weights = w
        root: Box = tuple((0, d) for d in self.dims)  # type: ignore[assignment]
        self.root = self._build(root, 0, n)
        self.leaves: list[Box] = [None] * n  # type: ignore[list-item]
        for leaf in self.walk():
            if leaf.is_leaf:
                self.leaves[leaf.parts[0]] = leaf.box

    def _build(self, box: Box, a: int, b: int) -> KdNode:
        if b - a == 1:
            return KdNode(box, (a, b))
        m = a + (b - a) // 2
        frac = float(self.weights[a:m].sum() / self.weights[a:b].sum())
        axis = self._axis(box)
        lo, hi = box[axis]
        s = lo + int(round(frac * (hi - lo)))
        # each side keeps at least one plane, and enough voxels for its parts
        s = min(max(s, lo + 1), hi - 1)
        area = voxels(box) // (hi - lo)
        while (s - lo) * area < m - a and s < hi - 1:
            s += 1
        while (hi - s) * area < b - m and s > lo + 1:
            s -= 1
        return KdNode(box, (a, b), axis, s, self._build(_with(box, axis, lo, s), a, m),
                      self._build(_with(box, axis, s, hi), m, b))

    def _axis(self, box: Box) -> int:
        ext = [(hi - lo) * sp if hi - lo >= 2 else -1.0 for (lo, hi), sp in zip(box, self.spacing)]
        axis = int(np.argmax(ext))
        if ext[axis] < 0:
            raise ShapeError(f"box {box} is too small to split further")
        return axis

    def splits(self) -> list[KdNode]:
        """The internal nodes, depth-first with the low child first: the order
        :meth:`with_planes` takes their planes in."""
        return [n for n in self.walk() if not n.is_leaf]

    def with_planes(self, planes: Sequence[int]) -> "KdTree":
        """The same tree (axes, parts per side) with its split planes moved to
        ``planes`` (one per node of :meth:`splits`), each kept inside its node's
        box so that every leaf owns at least one plane per axis."""
        return _PlanedTree(self, planes)

    def walk(self):
        """Nodes depth-first, low child before high child."""
        stack = [self.root]
        while stack:
            node = stack.pop()
            yield node
            if not node.is_leaf:
                stack.append(node.high)  # type: ignore[arg-type]
                stack.append(node.low)  # type: ignore[arg-type]

    def visibility_order(self, camera, origin: Sequence[float] = (0.0, 0.0, 0.0),
                         orientation: Any = None) -> list[int]:
        """Leaf indices front to back for ``camera`` (grid ``origin`` and this tree's
        spacing; the planes are in the index frame of a volume oriented by
        ``orientation``, where the eye and the view direction are moved first)."""
        from ..model.orientation import to_index_frame, vector_to_index_frame
        eye = to_index_frame(camera.position, origin, orientation)
        direction = vector_to_index_frame(camera.direction, orientation)
        order: list[int] = []
        stack = [self.root]
        while stack:
            node = stack.pop()
            if node.is_leaf:
                order.append(node.parts[0])
                continue
            a = node.axis
            plane = origin[a] + node.split * self.spacing[a]
            if camera.orthographic:
                low_first = direction[a] >= 0.0
            else:
                low_first = eye[a] < plane
            first, second = (node.low, node.high) if low_first else (node.high, node.low)
            stack.append(second)
            stack.append(first)
        return order


def grid_split(dims: Sequence[int], n: int, spacing: Sequence[float] = (1.0, 1.0, 1.0)) -> KdTree:
    """A regular px × py × pz split with px·py·pz = n matched to the aspect ratio.

    Picks the factorisation whose bricks have the least total surface (the most
    cube-like bricks), and builds it as a kd-tree of axis-wise splits.
    """
    n = int(n)
    ext = [d * s for d, s in zip(dims, spacing)]
    best = None
    for px in range(1, n + 1):
        if n % px:
            continue
        for py in range(1, n // px + 1):
            if (n // px) % py:
                continue
            pz = n // px // py
            p = (px, py, pz)
            if any(pi > d for pi, d in zip(p, dims)):
                continue
            b = [e / pi for e, pi in zip(ext, p)]
            surface = n * 2 * (b[0] * b[1] + b[1] * b[2] + b[0] * b[2])
            if best is None or surface < best[0] - 1e-12:
                best = (surface, p)
    if best is None:
        raise ShapeError(f"cannot factor {n} parts onto a grid of {tuple(dims)} voxels")
    return _GridTree(dims, best[1], spacing)


class _GridTree(KdTree):
    """A kd-tree whose splits cut the grid into equal slabs axis by axis."""

    def __init__(self, dims: Sequence[int], factors: Sequence[int], spacing: Sequence[float]) -> None:
        self.factors = tuple(int(f) for f in factors)
        self.cuts = [np.linspace(0, d, f + 1).round().astype(int) for d, f in zip(dims, self.factors)]
        super().__init__(dims, math.prod(self.factors), None, spacing)

    def _build(self, box: Box, a: int, b: int) -> KdNode:
        if b - a == 1:
            return KdNode(box, (a, b))
        # split the longest remaining run of slabs along the first axis that has one
        for axis in (0, 1, 2):
            cuts = [c for c in self.cuts[axis] if box[axis][0] < c < box[axis][1]]
            if cuts:
                break
        slabs = len(cuts) + 1
        k = slabs // 2  # slabs on the low side
        mid = cuts[k - 1]
        m = a + (b - a) // slabs * k
        lo, hi = box[axis]
        return KdNode(box, (a, b), axis, int(mid), self._build(_with(box, axis, lo, int(mid)), a, m),
                      self._build(_with(box, axis, int(mid), hi), m, b))


class _PlanedTree(KdTree):
    """A kd-tree with the structure of ``base`` and the given split planes."""

    def __init__(self, base: KdTree, planes: Sequence[int]) -> None:
        self._base = [(n.axis, n.parts) for n in base.splits()]
        if len(planes) != len(self._base):
            raise ShapeError(f"{len(self._base)} split planes expected, got {len(planes)}")
        self._planes = [int(p) for p in planes]
        self._next = 0
        self.base = base
        super().__init__(base.dims, base.n, base.weights, base.spacing)

    def _build(self, box: Box, a: int, b: int) -> KdNode:
        if b - a == 1:
            return KdNode(box, (a, b))
        i = self._next
        self._next += 1
        axis, parts = self._base[i]
        m = a + (b - a) // 2
        lo, hi = box[axis]
        # each side keeps a plane for every part it holds (their own splits need room)
        s = min(max(self._planes[i], lo + (m - a)), hi - (b - m))
        low = self._build(_with(box, axis, lo, s), a, m)
        return KdNode(box, (a, b), axis, s, low, self._build(_with(box, axis, s, hi), m, b))

"""What a simulated frame looks like on screen, without rendering it: the
kd-tree split of the volume for N ranks, each rank's screen rectangle (the
renderer's own ``box_rect``), the samples its rays take and how many of its
pixels are covered, and the covered pixels of any span of ranks.

The volume is taken as dense (every sample inside it is taken and every ray
through it leaves a non-empty pixel: a CT-like default transfer function with
early termination off), so samples and coverage follow from the rays' chords
through each brick, integrated over a grid of rays (``rays`` per side of each
rectangle) and scaled to the pixels.  Spans (consecutive ranks in visibility
order) cover the screen projection of the bounding box of their bricks: a
convex polygon, exact for the subtrees of the kd-tree that the power-of-two
schedules merge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..decompose.kdtree import KdTree
from ..model.camera import Camera
from ..model.volume import Domain

Rect = tuple[int, int, int, int]


def _ray_dirs(camera: Camera, width: int, height: int, px: np.ndarray, py: np.ndarray):
    """Ray starts and unit directions through pixel centres (the renderer's formula)."""
    f, r, u = camera.basis()
    aspect = width / height
    if camera.orthographic:
        half_h = 0.5 * camera.view_height
    else:
        half_h = math.tan(math.radians(camera.fov) * 0.5)
    half_w = half_h * aspect
    sx = ((px + 0.5) / width) * 2.0 - 1.0
    sy = 1.0 - ((py + 0.5) / height) * 2.0
    off = r[None, :] * (sx * half_w)[:, None] + u[None, :] * (sy * half_h)[:, None]
    eye = np.asarray(camera.position, float)
    if camera.orthographic:
        return eye[None, :] + off, np.broadcast_to(f, off.shape)
    d = f[None, :] + off
    return np.broadcast_to(eye, d.shape), d / np.linalg.norm(d, axis=1, keepdims=True)


def chords(starts: np.ndarray, dirs: np.ndarray, lo, hi) -> np.ndarray:
    """Length of each ray inside the box [lo, hi] (0 for a miss); rays start at ``starts``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        t0 = (np.asarray(lo)[None, :] - starts) * inv
        t1 = (np.asarray(hi)[None, :] - starts) * inv
    tmin = np.where(np.isnan(t0), -np.inf, np.minimum(t0, t1))
    tmax = np.where(np.isnan(t1), np.inf, np.maximum(t0, t1))
    # a zero direction component: inside the slab or not at all
    zero = dirs == 0
    inside = (starts >= np.asarray(lo)[None, :]) & (starts <= np.asarray(hi)[None, :])
    tmin = np.where(zero, np.where(inside, -np.inf, np.inf), tmin)
    tmax = np.where(zero, np.where(inside, np.inf, -np.inf), tmax)
    near = np.maximum(tmin.max(axis=1), 0.0)
    far = tmax.min(axis=1)
    return np.maximum(far - near, 0.0)


def _hull(points: np.ndarray) -> np.ndarray:
    """Convex hull (counter-clockwise) of 2D points (monotone chain)."""
    pts = sorted(set(map(tuple, np.round(points, 9))))
    if len(pts) <= 2:
        return np.asarray(pts, float)

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.asarray(lower[:-1] + upper[:-1], float)


def polygon_area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


@dataclass
class FrameGeometry:
    """The screen side of one frame of a volume of ``dims`` split for ``n`` ranks."""

    dims: tuple[int, int, int]
    n: int
    size: tuple[int, int]
    step: float = 0.5
    azimuth: float = 30.0
    elevation: float = 20.0
    rays: int = 8
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: a camera of one's own (default: ``Camera.fit`` at ``azimuth``, ``elevation``)
    camera: Camera | None = None
    tree: KdTree = field(init=False)

    def __post_init__(self) -> None:
        from .. import _native
        self.dims = tuple(int(d) for d in self.dims)  # type: ignore[assignment]
        self.domain = Domain(self.dims, self.spacing, self.origin)
        w, h = self.size
        if self.camera is None:
            self.camera = Camera.fit(self.domain, self.azimuth, self.elevation, aspect=w / h)
        self.tree = KdTree(self.dims, self.n, None, self.spacing)
        self.order = self.tree.visibility_order(self.camera, self.domain.origin)
        self.dt = self.step * min(self.spacing)
        cam = self.camera.native()
        self.bounds = [self._world(b) for b in self.tree.leaves]
        self.rects: list[Rect] = [tuple(_native.box_rect(cam, w, h, lo, hi)) for lo, hi in self.bounds]
        self.samples = np.zeros(self.n)
        self.active = np.zeros(self.n)
        for i, (rect, (lo, hi)) in enumerate(zip(self.rects, self.bounds)):
            self.samples[i], self.active[i] = self._integrate(rect, lo, hi)
        self._polys: dict[tuple[int, int], tuple[np.ndarray, float, Rect]] = {}

    def measured(self, rects: Sequence[Rect], active: Sequence[float], samples: Sequence[float]) -> "FrameGeometry":
        """Replace the model's rectangles, covered pixels and samples by those a
        real frame had (the partial images' bounding boxes and statistics)."""
        self.rects = [tuple(int(v) for v in r) for r in rects]
        self.active = np.asarray(active, float)
        self.samples = np.asarray(samples, float)
        return self

    def _world(self, box):
        lo = tuple(o + b[0] * s for o, b, s in zip(self.origin, box, self.spacing))
        hi = tuple(o + min(b[1], n - 1) * s for o, b, s, n in zip(self.origin, box, self.spacing, self.dims))
        return lo, hi

    def _integrate(self, rect: Rect, lo, hi) -> tuple[float, float]:
        """(samples, covered pixels) of the box over ``rect``, from a grid of rays."""
        x0, y0, x1, y1 = rect
        if x1 <= x0 or y1 <= y0:
            return 0.0, 0.0
        nx, ny = min(self.rays, x1 - x0), min(self.rays, y1 - y0)
        px = x0 + (np.arange(nx) + 0.5) * (x1 - x0) / nx - 0.5
        py = y0 + (np.arange(ny) + 0.5) * (y1 - y0) / ny - 0.5
        gx, gy = np.meshgrid(px, py)
        starts, dirs = _ray_dirs(self.camera, self.size[0], self.size[1], gx.ravel(), gy.ravel())
        c = chords(starts, dirs, lo, hi)
        per_ray = (x1 - x0) * (y1 - y0) / (nx * ny)
        return float(c.sum() / self.dt * per_ray), float(np.count_nonzero(c > 0) * per_ray)

    def sample_rows(self, rows: int = 256) -> np.ndarray:
        """Samples of the whole volume per image row (for sort-first strips)."""
        w, h = self.size
        lo, hi = self._world(tuple((0, d) for d in self.dims))
        ny = min(rows, h)
        nx = min(rows, w)
        px = (np.arange(nx) + 0.5) * w / nx - 0.5
        py = (np.arange(ny) + 0.5) * h / ny - 0.5
        gx, gy = np.meshgrid(px, py)
        starts, dirs = _ray_dirs(self.camera, w, h, gx.ravel(), gy.ravel())
        c = chords(starts, dirs, lo, hi).reshape(ny, nx)
        per_row = c.sum(axis=1) / self.dt * (w / nx)
        return np.repeat(per_row, int(math.ceil(h / ny)))[:h] * 1.0

    # -- coverage of spans ---------------------------------------------------------
    def _poly(self, span: tuple[int, int]) -> tuple[np.ndarray, float, Rect]:
        got = self._polys.get(span)
        if got is None:
            boxes = [self.tree.leaves[self.order[p]] for p in range(span[0], span[1])]
            box = tuple((min(b[a][0] for b in boxes), max(b[a][1] for b in boxes)) for a in range(3))
            lo, hi = self._world(box)
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            pts = np.array([self._project(c) for c in corners])
            poly = _hull(pts)
            content = (math.floor(pts[:, 0].min()), math.floor(pts[:, 1].min()),
                       math.ceil(pts[:, 0].max()), math.ceil(pts[:, 1].max()))
            got = self._polys[span] = (poly, polygon_area(poly), content)
        return got

    def _project(self, p) -> tuple[float, float]:
        f, r, u = self.camera.basis()
        w, h = self.size
        v = np.asarray(p, float) - np.asarray(self.camera.position, float)
        if self.camera.orthographic:
            half_h = 0.5 * self.camera.view_height
            sx, sy = v.dot(r) / (half_h * w / h), v.dot(u) / half_h
        else:
            depth = v.dot(f)
            half_h = math.tan(math.radians(self.camera.fov) * 0.5)
            sx, sy = v.dot(r) / depth / (half_h * w / h), v.dot(u) / depth / half_h
        return ((sx + 1.0) * 0.5 * w, (1.0 - sy) * 0.5 * h)

    def covered(self, span: tuple[int, int], rect: Rect) -> tuple[int, int]:
        """(non-empty pixels, runs) of the composite of ``span`` inside ``rect``:
        the span's covered fraction of its content rectangle, spread evenly
        over the part of ``rect`` that the content rectangle overlaps.

        One rank's fraction is its covered pixels over its rectangle; several
        ranks' is the smaller of the projected hull of their boxes and the sum
        of their covered pixels (the hull counts the pixels a transfer
        function leaves empty; the sum counts twice where footprints overlap),
        over the hull's bounding rectangle."""
        npix = max(0, rect[2] - rect[0]) * max(0, rect[3] - rect[1])
        if npix == 0:
            return 0, 0
        if span[1] - span[0] == 1:
            c = self.rects[self.order[span[0]]]
            area = float(self.active[self.order[span[0]]])
        else:
            _, hull, c = self._poly(span)
            area = min(hull, float(sum(self.active[self.order[p]] for p in range(span[0], span[1]))))
        frac = min(1.0, area / max(1, (c[2] - c[0]) * (c[3] - c[1])))
        ix = max(0, min(rect[2], c[2]) - max(rect[0], c[0]))
        iy = max(0, min(rect[3], c[3]) - max(rect[1], c[1]))
        nfull = int(round(frac * ix * iy))
        return nfull, min(npix, 2 * (rect[3] - rect[1]) + 1) if nfull < npix else 1


class Opaque:
    """Coverage of the traffic tables' synthetic frames: every pixel of every
    partial is non-empty (dense messages)."""

    def covered(self, span: tuple[int, int], rect: Rect) -> tuple[int, int]:
        npix = max(0, rect[2] - rect[0]) * max(0, rect[3] - rect[1])
        return npix, 1


def traffic_frame(n: int, size: Sequence[int] = (32, 512)) -> tuple[list[Rect], list[int]]:
    """The rectangles and visibility order :func:`diaphane.composite.traffic.simulate` uses."""
    w, h = int(size[0]), int(size[1])
    order = [int(v) for v in np.random.default_rng(n).permutation(n)]
    return [(0, 0, w, h)] * n, order

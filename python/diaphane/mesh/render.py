"""Rendering meshes (and regular volumes) by cell projection: the
``projection`` row of the backend table (:mod:`diaphane.render.backends`).

:func:`project_partial` renders one rectangle of a scene into a
:class:`~diaphane.model.image.Partial` (sort-first strips: a strip holds exactly
the pixels of the full image), for a :class:`Mesh` or for a regular
:class:`~diaphane.Volume`, whose voxel cells are split into six tetrahedra
each with opacity per ``min(spacing)`` as for the ray caster: the classic case
of the visibility-graph renderer.  :func:`diaphane.render` and every driver
reach it through the table.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import numpy as np

from ..errors import DataError, SceneError
from ..model import orientation
from ..model.image import Partial
from ..model.scene import Scene, crop_value
from ..model.volume import Brick, Volume
from .mesh import Mesh

#: The most tetrahedra ``renderer="projection"`` builds from a volume.
MAX_VOLUME_TETS = 6_000_000


def thread_profile(threads: list[dict], wall: float) -> dict:
    """The execution profile of a frame: per thread and as shares of threads × wall
    (start-up, rendering, synchronisation, waiting for ready cells, end-of-frame
    imbalance), with the task-length histogram (bins of powers of two ns)."""
    cats = ("startup", "render", "sync", "wait", "imbalance")
    total = max(wall * len(threads), 1e-300)
    shares = {c: sum(t[c] for t in threads) / total for c in cats}
    hist = np.sum([t["histogram"] for t in threads], axis=0).astype(int).tolist() if threads else []
    tasks = sum(t["tasks"] for t in threads)
    render = sum(t["render"] for t in threads)
    return {"wall": wall, "threads": threads, "shares": shares, "histogram": hist, "tasks": tasks,
            "mean_task": render / tasks if tasks else 0.0}


def project_partial(target: Any, scene: Scene, *, rect: Sequence[int] | None = None, threads: int | None = None,
                    progress: Callable[[int, int], Any] | None = None, **_: Any) -> Partial:
    """Render ``rect`` of ``scene`` by cell projection of ``target`` (a mesh, or a
    volume's voxel cells); the ray casters' own options (tile, skipping, GPU
    budget) do not apply and are ignored."""
    from .. import _native
    if isinstance(target, Brick):
        raise SceneError("cell projection renders a whole volume or mesh, not one brick of it (use sort-first "
                         "for parallel cell projection)")
    if scene.shading is not False:
        raise SceneError("shading is not available for cell projection (meshes and renderer='projection')")
    if isinstance(target, Volume):
        mesh, u = volume_as_mesh(target), min(target.spacing)
    elif isinstance(target, Mesh):
        mesh, u = target, scene.unit_distance if scene.unit_distance is not None else target.median_edge_length
    else:
        raise SceneError(f"cell projection renders a diaphane.Mesh or Volume, got {type(target).__name__}")
    info = scene.method_info
    out = _native.render_mesh(mesh.native(), scene.camera.native(), scene.width, scene.height,
                              scene.transfer_function.native(), rect=rect, method=info["name"], unit_distance=u,
                              early_termination=scene.early_termination, threads=threads, progress=progress,
                              clip_planes=world_planes(target, scene) or None)
    keys = ("seconds", "segments", "cells", "kept", "face_edges", "gap_edges", "boundary_fragments", "hidden", "cycles",
            "cycle_cells", "largest_cycle", "setup_seconds")
    stats = {k: out[k] for k in keys}
    stats["renderer"] = "projection"
    stats["unit_distance"] = u
    stats["samples"] = out["segments"]
    stats["profile"] = thread_profile(out["threads"], out["loop_seconds"])
    return Partial(method=info["name"], kind=out["kind"], rect=tuple(out["rect"]), size=scene.size,
                   bbox=out["bbox"], rgba=out.get("rgba"), value=out.get("value"), count=out.get("count"),
                   stats=stats)


def world_planes(target: Any, scene: Scene) -> list:
    """The scene's clip planes and crop box as world-space ``(point, normal)``
    planes (DESIGN §6: the crop box is six axis planes).  Each ray keeps the
    part of it that every plane keeps, so the cut is exact, not per sample.  A
    crop in voxels needs a volume, whose index axes (its direction) the
    planes follow."""
    planes = [(tuple(map(float, q)), tuple(map(float, n))) for q, n in scene.clip_planes]
    box = crop_value(scene.crop)
    if box is None:
        return planes
    lo, hi = (np.asarray(b, np.float64) for b in box)
    if scene.crop_space == "voxel":
        if not isinstance(target, Volume):
            raise SceneError(f"crop_space='voxel' needs a volume; {target!r} has no voxels: give the crop in world "
                             f"units (crop_space='world')")
        d = orientation.matrix(target.direction)
        s, o = np.asarray(target.spacing, np.float64), np.asarray(target.origin, np.float64)
        lo, hi, axes = o + d @ (lo * s), o + d @ (hi * s), d.T
    elif scene.crop_space == "world":
        axes = np.eye(3)
    else:
        raise SceneError(f"crop_space must be 'world' or 'voxel', got {scene.crop_space!r}")
    for a in range(3):
        planes.append((tuple(map(float, lo)), tuple(map(float, axes[a]))))
        planes.append((tuple(map(float, hi)), tuple(map(float, -axes[a]))))
    return planes


def kuhn_tetrahedra(dims: Sequence[int]) -> np.ndarray:
    """Six tetrahedra per voxel cell of a grid of ``dims = (nx, ny, nz)`` points
    (x fastest), all around the cell's main diagonal: neighbouring cells cut
    their shared faces the same way."""
    nx, ny, nz = (int(d) for d in dims)
    i, j, k = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), np.arange(nz - 1), indexing="ij")
    base = ((k * ny + j) * nx + i).ravel().astype(np.int64)
    step = {"x": 1, "y": nx, "z": nx * ny}
    out = []
    far = base + 1 + nx + nx * ny
    for a, b, even in (("x", "y", True), ("x", "z", False), ("y", "x", False), ("y", "z", True), ("z", "x", True),
                       ("z", "y", False)):
        p1, p2 = base + step[a], base + step[a] + step[b]
        # odd orders of the axes wind the other way: swap to keep VTK's orientation
        out.append(np.stack([base, p1, p2, far] if even else [base, p2, p1, far], axis=1))
    return np.concatenate(out).astype(np.uint32)


def volume_as_mesh(volume) -> Mesh:
    """The volume's voxel cells as a tetrahedral :class:`Mesh` (cached on the volume)."""
    cached = getattr(volume, "_as_mesh", None)
    if cached is not None:
        return cached
    nx, ny, nz = volume.dims
    n_tets = 6 * (nx - 1) * (ny - 1) * (nz - 1)
    if n_tets > MAX_VOLUME_TETS:
        raise DataError(f"{volume!r}: renderer='projection' splits the voxel cells into {n_tets} tetrahedra, more than "
                        f"the limit of {MAX_VOLUME_TETS}; use the ray caster (renderer='cpu') for volumes this large")
    sx, sy, sz = volume.spacing
    k, j, i = np.meshgrid(sz * np.arange(nz), sy * np.arange(ny), sx * np.arange(nx), indexing="ij")
    local = np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1)
    # world = origin + direction · (i sx, j sy, k sz) (DESIGN §6): an oriented
    # volume's cells stand where the ray caster samples them
    d = orientation.matrix(volume.direction)
    points = np.asarray(volume.origin, np.float64) + (local if orientation.is_identity(volume.direction) else local @ d.T)
    tets = kuhn_tetrahedra(volume.dims)
    if np.linalg.det(d) < 0:
        tets = tets[:, [0, 2, 1, 3]]  # a reflection turns every cell inside out: keep VTK's orientation
    values = np.asarray(volume.array, dtype=np.float32).reshape(-1)
    nan = np.isnan(values)
    if nan.any():
        # a voxel cell with a NaN among its eight corners is transparent (DESIGN §2,
        # as for the ray caster): all six of its tetrahedra go, not only those
        # that touch the NaN corner
        c = nan.reshape(nz, ny, nx)
        cell = np.zeros((nz - 1, ny - 1, nx - 1), bool)
        for dz in (0, 1):
            for dy in (0, 1):
                for dx in (0, 1):
                    cell |= c[dz:nz - 1 + dz, dy:ny - 1 + dy, dx:nx - 1 + dx]
        # kuhn_tetrahedra lists the cells x slowest, z fastest, six times over
        tets = tets[~np.tile(cell.transpose(2, 1, 0).ravel(), 6)]
    mesh = Mesh.from_tetrahedra(points, np.ascontiguousarray(tets), {"value": values}, name=volume.name)
    volume._as_mesh = mesh
    return mesh

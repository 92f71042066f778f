"""Rendering meshes (and regular volumes) by cell projection.

``render_mesh`` is what :func:`diaphane.render` calls for a :class:`Mesh`;
``render_mesh_partial`` renders one rectangle into a
:class:`~diaphane.render.Partial` for the drivers (sort-first strips: a strip
holds exactly the pixels of the full image).  ``render_volume_projection``
renders a regular :class:`~diaphane.Volume` by cell projection (the voxel
cells split into six tetrahedra each, opacity per ``min(spacing)`` as for the
ray caster): the classic case of the visibility-graph renderer.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import numpy as np

from ..camera import Camera
from ..errors import DataError, SceneError
from ..image import Image
from ..render import Partial, _size, early_termination_arg, finish, frame_args
from ..transfer import TransferFunction
from .mesh import Mesh

#: The most tetrahedra ``renderer="projection"`` builds from a volume.
MAX_VOLUME_TETS = 6_000_000


def _unit_distance(mesh: Mesh, unit_distance: Any) -> float:
    if unit_distance is None:
        return mesh.median_edge_length
    try:
        u = float(unit_distance)
    except (TypeError, ValueError) as exc:
        raise SceneError(f"unit_distance must be a positive length, got {unit_distance!r}") from exc
    if not (math.isfinite(u) and u > 0):
        raise SceneError(f"unit_distance must be a positive length, got {unit_distance!r}")
    return u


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


def render_mesh_partial(mesh: Mesh, camera: Camera, tf: TransferFunction, width: int, height: int, *,
                        method: str = "composite", rect: Sequence[int] | None = None, threads: int | None = None,
                        unit_distance: Any = None, early_termination: Any = 0.99,
                        progress: Callable[[int, int], Any] | None = None) -> Partial:
    """Render ``rect`` of a mesh frame (no defaults: the caller fixes camera and tf)."""
    from .. import _native
    if not isinstance(mesh, Mesh):
        raise SceneError(f"mesh must be a diaphane.Mesh, got {type(mesh).__name__}")
    w, h, info, rect = frame_args(camera, tf, width, height, method, rect)
    u = _unit_distance(mesh, unit_distance)
    out = _native.render_mesh(mesh.native(), camera.native(), w, h, tf.native(), rect=rect, method=info["name"],
                              unit_distance=u, early_termination=early_termination_arg(early_termination),
                              threads=threads, progress=progress)
    keys = ("seconds", "segments", "cells", "kept", "face_edges", "gap_edges", "boundary_fragments", "cycles",
            "cycle_cells", "largest_cycle", "setup_seconds")
    stats = {k: out[k] for k in keys}
    stats["renderer"] = "projection"
    stats["unit_distance"] = u
    stats["samples"] = out["segments"]
    stats["profile"] = thread_profile(out["threads"], out["loop_seconds"])
    return Partial(method=info["name"], kind=out["kind"], rect=tuple(out["rect"]), size=(w, h), bbox=out["bbox"],
                   rgba=out.get("rgba"), value=out.get("value"), count=out.get("count"), stats=stats)


def _reject(shading: Any, crop: Any) -> None:
    if shading not in (None, False):
        raise SceneError("shading is not available for cell projection (meshes and renderer='projection')")
    if crop is not None:
        raise SceneError("crop is not available for cell projection (meshes and renderer='projection')")


def render_mesh(mesh: Mesh, camera: Camera | None = None, tf: TransferFunction | None = None, width: int = 512,
                height: int = 512, *, method: str = "composite", rect: Sequence[int] | None = None,
                threads: int | None = None, unit_distance: Any = None, early_termination: Any = 0.99,
                progress: Callable[[int, int], Any] | None = None, shading: Any = False, crop: Any = None) -> Image:
    """Render a mesh: :func:`diaphane.render` for a :class:`Mesh`.

    Opacity is per ``unit_distance`` world units (default: the mesh's median
    edge length).  The camera defaults to ``Camera.fit(mesh)``, the transfer
    function to the default ramp over the field's finite range.
    """
    _reject(shading, crop)
    w, h = _size(width, height)
    if camera is None:
        camera = Camera.fit(mesh, aspect=w / h)
    if tf is None:
        lo, hi = mesh.value_range
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise SceneError(f"{mesh!r} has no finite value; give a transfer function explicitly")
        tf = TransferFunction.default((lo, hi if hi > lo else lo + 1.0))
    part = render_mesh_partial(mesh, camera, tf, w, h, method=method, rect=rect, threads=threads,
                               unit_distance=unit_distance, early_termination=early_termination, progress=progress)
    return finish(part, tf)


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
    ox, oy, oz = volume.origin
    z, y, x = np.meshgrid(oz + sz * np.arange(nz), oy + sy * np.arange(ny), ox + sx * np.arange(nx), indexing="ij")
    points = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    values = np.asarray(volume.array, dtype=np.float32).reshape(-1)
    mesh = Mesh.from_tetrahedra(points, kuhn_tetrahedra(volume.dims), {"value": values}, name=volume.name)
    volume._as_mesh = mesh
    return mesh


def render_volume_projection(volume, camera: Camera | None = None, tf: TransferFunction | None = None,
                             width: int = 512, height: int = 512, *, method: str = "composite",
                             early_termination: Any = 0.99, rect: Sequence[int] | None = None,
                             threads: int | None = None, progress: Callable[[int, int], Any] | None = None,
                             shading: Any = False, crop: Any = None) -> Image:
    """``render(volume, ..., renderer="projection")``: cell projection of the voxel
    cells, opacity per ``min(spacing)`` (the ray caster's reference step)."""
    from ..render import default_transfer_function
    _reject(shading, crop)
    w, h = _size(width, height)
    if camera is None:
        camera = Camera.fit(volume, aspect=w / h)
    if tf is None:
        tf = default_transfer_function(volume)
    mesh = volume_as_mesh(volume)
    part = render_mesh_partial(mesh, camera, tf, w, h, method=method, rect=rect, threads=threads,
                               unit_distance=min(volume.spacing), early_termination=early_termination,
                               progress=progress)
    return finish(part, tf)

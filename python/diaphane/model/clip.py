"""Clip planes (DESIGN §6): up to six ``(point, normal)`` planes in world
space; a sample is kept when it lies on the non-negative side of every plane,
``normal · (p - point) >= 0``.  The renderer decides it per sample position,
like the ownership of bricks, so a clipped frame is the same in parallel.

In a scene file the planes are ``"clip_planes": [[[x, y, z], [nx, ny, nz]], ...]``;
on the command line ``--clip X,Y,Z,NX,NY,NZ`` (repeatable).

>>> clip_value([((0, 0, 0), (0, 0, 2))])
(((0.0, 0.0, 0.0), (0.0, 0.0, 2.0)),)
"""

from __future__ import annotations

from typing import Any

from ..errors import SceneError
from . import orientation
from .camera import _vec

#: the most planes a scene may have (the renderer's limit)
MAX_CLIP_PLANES = 6

Plane = tuple[tuple[float, float, float], tuple[float, float, float]]


def clip_value(planes: Any) -> tuple[Plane, ...]:
    """``planes`` (a sequence of ``(point, normal)``, or None) as a tuple of
    float triples, checked: at most six, finite, normals not zero."""
    if planes is None:
        return ()
    try:
        items = list(planes)
    except TypeError as exc:
        raise SceneError(f"clip_planes must be a list of (point, normal) pairs, got {planes!r}") from exc
    if len(items) > MAX_CLIP_PLANES:
        raise SceneError(f"clip_planes: at most {MAX_CLIP_PLANES} planes, got {len(items)}")
    out = []
    for i, plane in enumerate(items):
        try:
            point, normal = plane
        except (TypeError, ValueError) as exc:
            raise SceneError(f"clip_planes[{i}] must be a (point, normal) pair, got {plane!r}") from exc
        p, n = _vec(point, f"clip_planes[{i}] point", ""), _vec(normal, f"clip_planes[{i}] normal", "")
        if not any(n):
            raise SceneError(f"clip_planes[{i}]: the normal is zero")
        out.append((p, n))
    return tuple(out)


def clip_arg(volume: Any, planes: tuple[Plane, ...]) -> list[Plane] | None:
    """The planes as the renderer takes them, in the frame its rays are cast in:
    world space, or for a volume with a ``direction`` (its index axes rotated in
    the world) that volume's index frame ``origin + directionᵀ (p - origin)``
    (:mod:`.orientation`, where the renderer carries its rays)."""
    if not planes:
        return None
    direction = getattr(volume, "direction", None)
    if orientation.is_identity(direction):
        return list(planes)
    return [(tuple(map(float, orientation.to_index_frame(p, volume.origin, direction))),
             tuple(map(float, orientation.vector_to_index_frame(n, direction)))) for p, n in planes]


def clip_to_json(planes: tuple[Plane, ...]) -> list:
    return [[list(p), list(n)] for p, n in planes]

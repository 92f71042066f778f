"""Orientation of a volume in world space (shared/DESIGN.md §6).

``direction`` is an orthonormal 3×3 matrix (a rotation or a reflection) whose
columns are the world directions of the x, y, z index axes:
``world = origin + direction @ (i * sx, j * sy, k * sz)``.  The stored array is
used as it is; the renderer carries rays into the *index frame*, where voxel
``(i, j, k)`` sits at ``origin + (i, j, k) * spacing``, by
``p_index = origin + direction.T @ (p_world - origin)``.  Bricks, ghosts, the
lattice and the kd-tree all live in that frame, so parallel == serial holds
for any orientation.

For readers that know anatomy, world space is RAS+ (+x to the patient's right,
+y anterior, +z superior); DICOM's and NRRD's LPS coordinates are converted by
negating x and y (:func:`lps_to_ras`).

Shear is refused: a header whose axes are not perpendicular raises
:class:`~diaphane.errors.DataError` naming the angle between them.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from ..errors import DataError

Direction = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]

IDENTITY: Direction = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

#: how far from orthonormal a user's matrix may be (per entry of DᵀD − I); readers'
#: float32 headers are re-orthonormalised within :data:`HEADER_TOLERANCE`
TOLERANCE = 1e-6
HEADER_TOLERANCE = 1e-4

#: sign flips that take a world frame named by NRRD's ``space`` to RAS+
SPACES_TO_RAS = {
    "right-anterior-superior": (1, 1, 1), "ras": (1, 1, 1),
    "left-posterior-superior": (-1, -1, 1), "lps": (-1, -1, 1),
    "left-anterior-superior": (-1, 1, 1), "las": (-1, 1, 1),
}


def _as_matrix(value: Any, what: str) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{what}: direction must be a 3x3 matrix of numbers, got {value!r}") from exc
    if m.shape != (3, 3):
        raise DataError(f"{what}: direction must be a 3x3 matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise DataError(f"{what}: direction must be finite, got {m.tolist()}")
    return m


def _angles(m: np.ndarray) -> str:
    """The angles between the columns of ``m``, for a shear message."""
    n = m / np.linalg.norm(m, axis=0)
    out = []
    for a, b in ((0, 1), (0, 2), (1, 2)):
        deg = math.degrees(math.acos(max(-1.0, min(1.0, float(n[:, a] @ n[:, b])))))
        out.append(f"{'xyz'[a]}{'xyz'[b]} {deg:.3f}°")
    return ", ".join(out)


def as_direction(value: Any, what: str = "volume", tolerance: float = TOLERANCE) -> Direction:
    """``value`` as an orthonormal matrix (tuple of rows), or a :class:`DataError`.

    ``None`` is the identity.  Within ``tolerance`` the matrix is snapped to the
    nearest orthonormal one (polar decomposition), so rounding in a header never
    reaches the renderer; beyond it the matrix is refused as shear or scaling.
    """
    if value is None:
        return IDENTITY
    m = _as_matrix(value, what)
    norms = np.linalg.norm(m, axis=0)
    if not np.all(norms > 0):
        raise DataError(f"{what}: direction has a zero column: {m.tolist()}")
    n = m / norms
    if np.abs(n.T @ n - np.eye(3)).max() > tolerance:
        raise DataError(f"{what}: the grid axes are not perpendicular (shear is not supported): angles "
                        f"{_angles(m)}")
    if np.abs(norms - 1).max() > tolerance:
        raise DataError(f"{what}: direction columns must be unit vectors (spacing is separate), "
                        f"got lengths {np.round(norms, 6).tolist()}")
    u, _, vt = np.linalg.svd(m)
    m = u @ vt
    m[np.abs(m) < 1e-15] = 0.0
    if np.array_equal(m, np.eye(3)):
        return IDENTITY
    return tuple(tuple(float(v) for v in row) for row in m)  # type: ignore[return-value]


def from_axes(path: str, axes: Any) -> tuple[tuple[float, float, float], Direction]:
    """``(spacing, direction)`` from a header's 3x3 matrix whose columns are the
    world steps of the i, j, k index axes (direction times spacing)."""
    m = _as_matrix(axes, path)
    norms = np.linalg.norm(m, axis=0)
    if not np.all(norms > 0):
        raise DataError(f"{path}: an index axis has a zero world step (axes {m.tolist()})")
    return tuple(float(n) for n in norms), as_direction(m / norms, path, HEADER_TOLERANCE)  # type: ignore


def lps_to_ras(direction: Any, origin: Sequence[float]) -> tuple[np.ndarray, tuple[float, float, float]]:
    """Direction (or axes) and origin given in LPS world coordinates, in RAS+."""
    flip = np.array([-1.0, -1.0, 1.0])
    return np.asarray(direction, np.float64) * flip[:, None], tuple(float(v) for v in np.multiply(origin, flip))


def is_identity(direction: Any) -> bool:
    return direction is None or tuple(map(tuple, direction)) == IDENTITY


def matrix(direction: Any) -> np.ndarray:
    return np.eye(3) if direction is None else np.asarray(direction, np.float64)


def index_to_world(spacing: Sequence[float], origin: Sequence[float], direction: Any) -> np.ndarray:
    """The 4x4 matrix taking homogeneous voxel indices ``(i, j, k, 1)`` to world points."""
    out = np.eye(4)
    out[:3, :3] = matrix(direction) * np.asarray(spacing, np.float64)[None, :]
    out[:3, 3] = origin
    return out


def world_corners(dims: Sequence[int], spacing: Sequence[float], origin: Sequence[float],
                  direction: Any) -> np.ndarray:
    """The 8 world corners of the box of voxel centres, shape (8, 3)."""
    ext = np.array([(n - 1) * s for n, s in zip(dims, spacing)], np.float64)
    local = np.array([[(c >> a & 1) * ext[a] for a in range(3)] for c in range(8)])
    return np.asarray(origin, np.float64) + local @ matrix(direction).T


def to_index_frame(point: Sequence[float], origin: Sequence[float], direction: Any) -> np.ndarray:
    """A world point in the index frame (``origin + Dᵀ (p − origin)``)."""
    o = np.asarray(origin, np.float64)
    return o + matrix(direction).T @ (np.asarray(point, np.float64) - o)


def vector_to_index_frame(v: Sequence[float], direction: Any) -> np.ndarray:
    return matrix(direction).T @ np.asarray(v, np.float64)


def axis_codes(direction: Any) -> str:
    """Anatomical letters of the world direction each index axis points toward
    (nibabel's convention: ``"RAS"`` is the identity, ``"LAS"`` has x flipped)."""
    m = matrix(direction)
    letters = (("L", "R"), ("P", "A"), ("I", "S"))
    out = []
    for a in range(3):
        w = int(np.argmax(np.abs(m[:, a])))
        out.append(letters[w][1 if m[w, a] > 0 else 0])
    return "".join(out)


def describe(direction: Any) -> str:
    """One line for ``diaphane info``: ``"RAS"``, ``"LAS (x flipped)"``,
    ``"ASR (axes permuted)"``, ``"oblique, nearest RAS (rotated 30°)"``."""
    m = matrix(direction)
    codes = axis_codes(m)
    rounded = np.round(m)
    if np.array_equal(m, rounded):
        perm = [int(np.argmax(np.abs(m[:, a]))) for a in range(3)]
        notes = []
        flipped = [("xyz"[a]) for a in range(3) if m[perm[a], a] < 0]
        if perm != [0, 1, 2]:
            notes.append("axes permuted")
        if flipped:
            notes.append(f"{', '.join(flipped)} flipped")
        return codes + (f" ({'; '.join(notes)})" if notes else "")
    near = np.zeros((3, 3))
    for a in range(3):
        w = int(np.argmax(np.abs(m[:, a])))
        near[w, a] = math.copysign(1.0, m[w, a])
    rel = near.T @ m
    if np.linalg.det(rel) < 0:
        return f"oblique, nearest {codes}"
    angle = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(rel) - 1) / 2))))
    return f"oblique, nearest {codes} (rotated {angle:.1f}°)"

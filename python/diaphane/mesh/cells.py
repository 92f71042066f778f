"""Volume cell types and their split into tetrahedra.

Every cell is split as a cone from its vertex of smallest global index over
the faces that do not contain it, each quadrilateral face cut along the
diagonal through *its* vertex of smallest index (the rule of Dompierre et
al., "How to subdivide pyramids, prisms and hexahedra into tetrahedra",
1999).  A face shared by two cells is then cut the same way from both sides,
whatever their types, so the tetrahedra of neighbouring cells share whole
faces and the mesh stays conforming.  Faces containing the cone's apex are
cut through it, which is their own smallest vertex, so the rule holds there
too.  Hexahedra give six tetrahedra, wedges three, pyramids two.

Orientation: with the vertex orders of VTK (and meshio), the face lists below
wind outwards, so every tetrahedron of a valid cell has the same sign of
volume.  Cells whose tetrahedra disagree in sign are tangled (inverted);
cells of the minority sign of their type are inverted (a file whose cells
all have the opposite handedness is read as it is); cells with no
tetrahedron of non-negligible volume are degenerate.  Collapsed cells
(hexahedra with repeated vertices standing for wedges or pyramids) lose
only their empty tetrahedra.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Outward faces (local vertex indices) of each volume cell type, VTK order.
FACES: dict[str, tuple[tuple[int, ...], ...]] = {
    "tetra": ((1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1)),
    "pyramid": ((0, 3, 2, 1), (0, 1, 4), (1, 2, 4), (2, 3, 4), (3, 0, 4)),
    "wedge": ((0, 2, 1), (3, 4, 5), (0, 1, 4, 3), (1, 2, 5, 4), (2, 0, 3, 5)),
    "hexahedron": ((0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (3, 7, 6, 2), (0, 4, 7, 3), (1, 2, 6, 5)),
}

#: Corner count of each linear type.
CORNERS = {"tetra": 4, "pyramid": 5, "wedge": 6, "hexahedron": 8}

#: Higher-order types (meshio names) and the linear type of their corners,
#: which come first in their vertex lists.
QUADRATIC = {
    "tetra10": "tetra", "pyramid13": "pyramid", "pyramid14": "pyramid", "wedge12": "wedge",
    "wedge15": "wedge", "wedge18": "wedge", "hexahedron20": "hexahedron", "hexahedron24": "hexahedron",
    "hexahedron27": "hexahedron",
}

#: Relative volume (6 V / longest edge^3) at or below which a tetrahedron is degenerate.
DEGENERATE = 1e-10


def linear_type(kind: str) -> str | None:
    """The linear volume type of a meshio cell type, or None for other cells."""
    if kind in FACES:
        return kind
    return QUADRATIC.get(kind)


@dataclass
class Split:
    """Tetrahedra of a set of cells and what was dropped."""

    tets: np.ndarray        # (m, 4) int64, global point indices
    parent: np.ndarray      # (m,) int64, index of the cell each comes from
    degenerate: int         # cells with no usable tetrahedron
    inverted: int           # cells of the minority orientation or tangled


def _cone(kind: str, conn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tetrahedra (as the outward triangle reversed, then the apex) and parents."""
    n, nv = conn.shape
    apex_local = np.argmin(conn, axis=1)
    tets, parents = [], []
    rows = np.arange(n)
    for k in range(nv):
        sel = rows[apex_local == k]
        if sel.size == 0:
            continue
        c = conn[sel]
        apex = c[:, k]
        for face in FACES[kind]:
            if k in face:
                continue
            if len(face) == 3:
                tris = [(c[:, face[0]], c[:, face[1]], c[:, face[2]])]
            else:
                q = c[:, list(face)]
                j = np.argmin(q, axis=1)
                at = lambda off: q[np.arange(len(q)), (j + off) % 4]  # noqa: E731
                tris = [(at(0), at(1), at(2)), (at(0), at(2), at(3))]
            for a, b, t in tris:
                tets.append(np.stack([a, t, b, apex], axis=1))
                parents.append(sel)
    if not tets:
        return np.empty((0, 4), np.int64), np.empty(0, np.int64)
    return np.concatenate(tets), np.concatenate(parents)


def six_volumes(points: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Six times the signed volume of each tetrahedron, and its longest edge cubed."""
    p = points[tets]
    d1, d2, d3 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
    vol = np.einsum("ij,ij->i", np.cross(d1, d2), d3)
    edges = [d1, d2, d3, p[:, 2] - p[:, 1], p[:, 3] - p[:, 1], p[:, 3] - p[:, 2]]
    longest = np.max(np.stack([np.einsum("ij,ij->i", e, e) for e in edges]), axis=0)
    return vol, longest ** 1.5


def split(kind: str, conn: np.ndarray, points: np.ndarray) -> Split:
    """Split cells of one linear ``kind`` (connectivity ``conn``) into tetrahedra."""
    conn = np.asarray(conn, dtype=np.int64)
    n = len(conn)
    tets, parent = _cone(kind, conn)
    # collapsed cells (repeated vertices) give empty tetrahedra: not a defect
    s = np.sort(tets, axis=1)
    collapsed = np.any(s[:, 1:] == s[:, :-1], axis=1)
    tets, parent = tets[~collapsed], parent[~collapsed]
    vol, scale = six_volumes(points, tets)
    flat = np.abs(vol) <= DEGENERATE * scale
    sign = np.where(flat, 0, np.sign(vol)).astype(np.int64)
    pos = np.bincount(parent, weights=sign > 0, minlength=n)
    neg = np.bincount(parent, weights=sign < 0, minlength=n)
    usable = (pos + neg) > 0
    tangled = (pos > 0) & (neg > 0)
    majority = 1 if (pos > 0).sum() >= (neg > 0).sum() else -1
    good = usable & ~tangled & ((pos > 0) if majority > 0 else (neg > 0))
    keep = good[parent] & ~flat
    return Split(tets=tets[keep], parent=parent[keep], degenerate=int((~usable).sum()),
                 inverted=int((usable & ~good).sum()))

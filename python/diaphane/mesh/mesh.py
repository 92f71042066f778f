"""``Mesh``: an unstructured grid of volume cells with point and cell data.

The renderer sees tetrahedra: hexahedra, wedges and pyramids are split
consistently across shared faces (:mod:`diaphane.mesh.cells`), higher-order
cells by their corner points.  Point data are linear in each tetrahedron;
**cell data are rendered per cell**, constant over it (exactly the piecewise
constant field the file describes; nothing is averaged onto points).  A vector
field renders its magnitude, or one component with ``field="name:0"`` (or
``:x``, ``:y``, ``:z``).
"""

from __future__ import annotations

import math
import warnings
from typing import Any, Iterable, Mapping

import numpy as np

from ..errors import DataError, DataWarning
from . import cells as _cells

#: The most points or cells a mesh may have (indices are 32-bit in the renderer).
MAX_ITEMS = 2**31 - 2

_COMPONENTS = {"x": 0, "y": 1, "z": 2}


def _blocks(cells: Any) -> list[tuple[str, np.ndarray]]:
    if isinstance(cells, Mapping):
        items: Iterable = cells.items()
    else:
        items = cells
    out = []
    for item in items:
        kind, data = (item.type, item.data) if hasattr(item, "type") else item
        out.append((str(kind), np.asarray(data)))
    return out


class Mesh:
    """Volume cells on points, with named point and cell fields.

    Parameters
    ----------
    points : (n, 3) array
        Point coordinates in world units.
    cells : dict ``{type: (k, nv) array}`` or a list of ``(type, array)``
        Cell blocks with meshio's type names (``tetra``, ``hexahedron``,
        ``wedge``, ``pyramid`` and their higher-order variants; other cells,
        such as boundary triangles, are kept but not rendered).
    point_data : dict ``{name: (n,) or (n, c) array}``, optional
    cell_data : dict ``{name: [array per block]}``, optional
        One array per cell block, as meshio stores them.
    field : str, optional
        The field to render (default: the first point field, else the first
        cell field).
    name : str, optional
        Where the mesh came from (used in messages).

    Examples
    --------
    >>> import numpy as np, diaphane
    >>> pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    >>> m = diaphane.Mesh(pts, {"tetra": [[0, 1, 2, 3]]}, point_data={"f": pts[:, 0]})
    >>> m.n_cells, m.value_range
    (1, (0.0, 1.0))
    """

    def __init__(self, points: Any, cells: Any, point_data: Mapping | None = None,
                 cell_data: Mapping | None = None, field: str | None = None, name: str | None = None) -> None:
        self.name = name
        where = f"{name}: " if name else ""
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] not in (2, 3):
            raise DataError(f"{where}points must be an (n, 3) array, got shape {pts.shape}")
        if pts.shape[1] == 2:
            raise DataError(f"{where}the mesh is 2D (points have 2 coordinates); volume rendering needs 3D cells")
        if len(pts) > MAX_ITEMS:
            raise DataError(f"{where}{len(pts)} points exceed the limit of {MAX_ITEMS}")
        bad = ~np.isfinite(pts).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise DataError(f"{where}{int(bad.sum())} points are not finite (first: point {i} = {pts[i].tolist()})")
        self.points = pts
        self.blocks = _blocks(cells)
        volume = [(k, a) for k, a in self.blocks if _cells.linear_type(k)]
        if not volume:
            found = ", ".join(f"{k} x{len(a)}" for k, a in self.blocks) or "no cells at all"
            raise DataError(f"{where}no 3D cells (found: {found}); volume rendering needs tetrahedra, "
                            "hexahedra, wedges or pyramids")
        total = sum(len(a) for _, a in volume)
        if total > MAX_ITEMS:
            raise DataError(f"{where}{total} cells exceed the limit of {MAX_ITEMS}")
        for k, a in volume:
            need = _cells.CORNERS[_cells.linear_type(k)]
            if a.ndim != 2 or a.shape[1] < need or a.dtype.kind not in "iu":
                raise DataError(f"{where}{k} cells must be an integer (k, {need}+) array, got {a.dtype} {a.shape}")
            if a.size and (a.min() < 0 or a.max() >= len(pts)):
                i = int(np.flatnonzero((a < 0).any(axis=1) | (a >= len(pts)).any(axis=1))[0])
                raise DataError(f"{where}{k} cell {i} refers to point {a[i].tolist()} but the mesh has {len(pts)} points")
        self.point_data = {str(k): np.asarray(v) for k, v in (point_data or {}).items()}
        self.cell_data: dict[str, list[np.ndarray]] = {}
        for k, v in (cell_data or {}).items():
            arrs = [np.asarray(a) for a in (v if isinstance(v, (list, tuple)) else [v])]
            if len(arrs) != len(self.blocks) or any(len(a) != len(b[1]) for a, b in zip(arrs, self.blocks)):
                raise DataError(f"{where}cell field {k!r} does not have one value per cell of each block")
            self.cell_data[str(k)] = arrs
        for k, v in self.point_data.items():
            if len(v) != len(pts):
                raise DataError(f"{where}point field {k!r} has {len(v)} values for {len(pts)} points")
        self._split = None
        self._bounds = None
        self.skipped = {"degenerate": 0, "inverted": 0}
        self._handles: dict[str, Any] = {}
        self._ranges: dict[str, tuple[float, float]] = {}
        self.field = self._choose(field)

    @classmethod
    def from_tetrahedra(cls, points: Any, tets: np.ndarray, point_data: Mapping, name: str | None = None) -> "Mesh":
        """A mesh of tetrahedra known to be valid (as built by the library itself):
        no orientation or degeneracy checks."""
        m = cls(points, {"tetra": tets}, point_data=point_data, name=name)
        m._split = (np.ascontiguousarray(tets, dtype=np.uint32), np.arange(len(tets)))
        return m

    # -- fields ---------------------------------------------------------------
    @property
    def fields(self) -> dict[str, str]:
        """Field names and where they live (``"point"`` or ``"cell"``)."""
        out = {k: "point" for k in self.point_data}
        out.update({k: "cell" for k in self.cell_data if k not in out})
        return out

    def _choose(self, field: str | None) -> str | None:
        if field is None:
            return next(iter(self.fields), None)
        base = field.split(":")[0]
        if base not in self.fields:
            have = ", ".join(f"{k} ({v})" for k, v in self.fields.items()) or "none"
            raise DataError(f"{self._where()}no field {field!r}; fields: {have}")
        self._values_of(field)  # checks the component
        return field

    def _where(self) -> str:
        return f"{self.name}: " if self.name else ""

    def with_field(self, field: str) -> "Mesh":
        """The same mesh (sharing its arrays and tetrahedra) rendering another field."""
        m = object.__new__(Mesh)
        m.__dict__.update(self.__dict__)
        m._handles = self._handles
        m._ranges = self._ranges
        m.field = self._choose(field)
        return m

    def _values_of(self, field: str) -> tuple[np.ndarray, bool]:
        """The scalar values of ``field`` (per point, or per cell of the 3D blocks) and per_cell."""
        base, _, comp = field.partition(":")
        if base in self.point_data:
            arr, per_cell = self.point_data[base], False
        else:
            arrs = [a for a, (k, _) in zip(self.cell_data[base], self.blocks) if _cells.linear_type(k)]
            arr, per_cell = np.concatenate(arrs) if arrs else np.empty(0), True
        arr = np.asarray(arr)
        if arr.dtype.kind not in "biuf":
            raise DataError(f"{self._where()}field {base!r} is not numeric ({arr.dtype})")
        if arr.ndim > 1 and arr.shape[1:] != (1,):
            flat = arr.reshape(len(arr), -1)
            if comp:
                c = _COMPONENTS.get(comp.lower(), None)
                if c is None:
                    try:
                        c = int(comp)
                    except ValueError:
                        raise DataError(f"{self._where()}field {field!r}: component must be 0.., x, y or z") from None
                if not 0 <= c < flat.shape[1]:
                    raise DataError(f"{self._where()}field {base!r} has {flat.shape[1]} components, not {comp!r}")
                arr = flat[:, c]
            else:
                arr = np.sqrt((flat.astype(np.float64) ** 2).sum(axis=1))
        elif comp:
            raise DataError(f"{self._where()}field {base!r} is scalar; it has no component {comp!r}")
        return np.ascontiguousarray(arr.reshape(len(arr)), dtype=np.float32), per_cell

    # -- cells ----------------------------------------------------------------
    @property
    def cell_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for k, a in self.blocks:
            counts[k] = counts.get(k, 0) + len(a)
        return counts

    @property
    def n_points(self) -> int:
        return len(self.points)

    @property
    def nbytes(self) -> int:
        """Bytes of the points, cells and fields held (what a step of a series costs)."""
        cells = sum(a.nbytes for _, a in self.blocks)
        data = sum(v.nbytes for v in self.point_data.values())
        data += sum(np.asarray(a).nbytes for arrs in self.cell_data.values() for a in arrs)
        return int(self.points.nbytes + cells + data)

    @property
    def domain(self):
        """What the drivers know of the mesh: its world box and value range."""
        from ..model.volume import Domain
        lo, hi = self.bounds
        return Domain((0, 0, 0), (1.0, 1.0, 1.0), tuple(lo), self.value_range, self.name, 1,
                      box=(tuple(lo), tuple(hi)))

    @property
    def n_cells(self) -> int:
        """Volume cells (what is rendered; other cells are not counted)."""
        return sum(len(a) for k, a in self.blocks if _cells.linear_type(k))

    def tetrahedra(self) -> tuple[np.ndarray, np.ndarray]:
        """(tets (m, 4) uint32, parent (m,) index of the volume cell each comes from)."""
        if self._split is None:
            tets, parents, degenerate, inverted, offset = [], [], 0, 0, 0
            quadratic = set()
            for k, a in self.blocks:
                lin = _cells.linear_type(k)
                if lin is None:
                    continue
                if lin != k:
                    quadratic.add(k)
                s = _cells.split(lin, a[:, :_cells.CORNERS[lin]], self.points)
                tets.append(s.tets)
                parents.append(s.parent + offset)
                degenerate += s.degenerate
                inverted += s.inverted
                offset += len(a)
            if quadratic:
                warnings.warn(f"{self._where()}{', '.join(sorted(quadratic))} cells are rendered by their corner "
                              "points (linearised)", DataWarning, stacklevel=3)
            if degenerate or inverted:
                warnings.warn(f"{self._where()}skipped {degenerate} degenerate and {inverted} inverted cells of "
                              f"{self.n_cells}", DataWarning, stacklevel=3)
            t = np.concatenate(tets)
            if len(t) == 0:
                raise DataError(f"{self._where()}no usable 3D cell: {degenerate} degenerate, {inverted} inverted")
            self._split = (t.astype(np.uint32), np.concatenate(parents))
            self.skipped = {"degenerate": degenerate, "inverted": inverted}
        return self._split

    # -- geometry -------------------------------------------------------------
    @property
    def bounds(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """Bounding box of the points of the volume cells."""
        if self._bounds is None:
            used = np.unique(np.concatenate([a[:, :_cells.CORNERS[_cells.linear_type(k)]].ravel()
                                             for k, a in self.blocks if _cells.linear_type(k)]))
            p = self.points[used]
            self._bounds = (tuple(float(v) for v in p.min(axis=0)), tuple(float(v) for v in p.max(axis=0)))
        return self._bounds

    @property
    def center(self) -> tuple[float, float, float]:
        lo, hi = self.bounds
        return tuple(0.5 * (a + b) for a, b in zip(lo, hi))

    @property
    def diagonal(self) -> float:
        lo, hi = self.bounds
        return math.dist(lo, hi)

    @property
    def median_edge_length(self) -> float:
        """The default ``unit_distance``: the median length of the tetrahedra's edges."""
        tets = self.tetrahedra()[0]
        p = self.points[tets[:: max(1, len(tets) // 200_000)].astype(np.int64)]
        lengths = [np.linalg.norm(p[:, j] - p[:, i], axis=1) for i, j in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))]
        return float(np.median(np.concatenate(lengths)))

    @property
    def value_range(self) -> tuple[float, float]:
        """Finite (min, max) of the rendered field (NaN, NaN when there is none)."""
        if self.field is None:
            return (math.nan, math.nan)
        if self.field not in self._ranges:
            v, _ = self._values_of(self.field)
            f = v[np.isfinite(v)]
            self._ranges[self.field] = (float(f.min()), float(f.max())) if f.size else (math.nan, math.nan)
        return self._ranges[self.field]

    def native(self):
        """The renderer's handle for the current field (built once per field)."""
        from .. import _native
        if self.field is None:
            raise DataError(f"{self._where()}the mesh has no point or cell field to render")
        if self.field not in self._handles:
            tets, parent = self.tetrahedra()
            values, per_cell = self._values_of(self.field)
            if per_cell:
                values = np.ascontiguousarray(values[parent])
            self._handles[self.field] = _native.MeshHandle(self.points, tets, values, per_cell)
        return self._handles[self.field]

    def describe(self) -> dict:
        """What ``diaphane info`` prints: cells by type, fields with ranges, bounds."""
        fields = {}
        for k, where in self.fields.items():
            v, _ = self._values_of(k)
            f = v[np.isfinite(v)]
            comps = (self.point_data[k] if where == "point" else self.cell_data[k][0]).reshape(
                len(self.point_data[k]) if where == "point" else len(self.cell_data[k][0]), -1).shape[1]
            fields[k] = {"where": where, "components": int(comps),
                         "range": [float(f.min()), float(f.max())] if f.size else None,
                         "non_finite": int(v.size - f.size)}
        return {"name": self.name, "points": self.n_points, "cells": self.cell_counts,
                "volume_cells": self.n_cells, "fields": fields, "field": self.field,
                "bounds": [list(b) for b in self.bounds]}

    def __repr__(self) -> str:
        label = f" {self.name}" if self.name else ""
        kinds = ", ".join(f"{v} {k}" for k, v in self.cell_counts.items())
        return f"<Mesh{label}: {self.n_points} points, {kinds}; field {self.field!r}>"

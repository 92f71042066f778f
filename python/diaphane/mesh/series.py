"""A time series of meshes: one file per step, read when a step is asked for.

It is a source like the volume series (``n_steps``, ``read_brick(None, t)``,
``value_range()``, ``domain``), so the drivers render it the same way: one
process, sort-first (every worker holds the step's mesh), or processor groups
that read their next steps ahead within the memory budget.  The steps may
differ in their cells; the field is the same.
"""

from __future__ import annotations

import glob as _glob
import math
import os
from typing import Sequence

import numpy as np

from ..errors import DataError, DataFileNotFound
from ..model.volume import Domain
from .io import open_mesh
from .mesh import Mesh


class MeshSeries:
    """Meshes of ``paths`` (in order), rendering ``field``."""

    format = "mesh-series"

    def __init__(self, paths: Sequence[str], field: str | None = None, name: str | None = None) -> None:
        if not paths:
            raise DataError(f"{name or 'mesh series'}: a time series needs at least one step")
        self.paths = [os.fspath(p) for p in paths]
        self.field = field
        self.path = name or self.paths[0]
        self.n_steps = len(self.paths)
        first = self.read_brick(None, 0)
        self._first = first
        #: bytes one step takes in memory (points, tetrahedra, values), for the read-ahead budget
        self.step_nbytes = first.nbytes
        self._range: tuple[float, float] | None = None

    def read_brick(self, box=None, t: int = 0) -> Mesh:
        if box is not None:
            raise DataError(f"{self.path}: a mesh is read whole, not by sub-box")
        if not 0 <= int(t) < self.n_steps:
            raise DataError(f"{self.path}: time step {t} out of range (0..{self.n_steps - 1})")
        if t == 0 and getattr(self, "_first", None) is not None:
            return self._first
        m = open_mesh(self.paths[int(t)], field=self.field)
        if self.field is None:
            self.field = m.field
        return m

    def volume(self, t: int = 0) -> Mesh:
        return self.read_brick(None, t)

    def value_range(self, steps: int = 8) -> tuple[float, float]:
        """Finite min/max of the field over up to ``steps`` steps spread evenly (first and last always)."""
        if self._range is None:
            picks = sorted({int(round(i * (self.n_steps - 1) / max(1, steps - 1))) for i in range(min(steps,
                                                                                                  self.n_steps))})
            lo, hi = math.inf, -math.inf
            for t in picks:
                a, b = self.read_brick(None, t).value_range
                if math.isfinite(a):
                    lo, hi = min(lo, a), max(hi, b)
            if not math.isfinite(lo):
                raise DataError(f"{self.path}: no finite value in the sampled steps")
            self._range = (lo, hi)
        return self._range

    @property
    def domain(self) -> Domain:
        lo, hi = (np.asarray(b, float) for b in self._first.bounds)
        return Domain((0, 0, 0), (1.0, 1.0, 1.0), tuple(lo), self.value_range(), self.path, self.n_steps,
                      box=(tuple(lo), tuple(hi)))

    def __repr__(self) -> str:
        return f"<MeshSeries {self.path!r} steps={self.n_steps} field={self.field!r}>"


def open_mesh_series(paths: str | os.PathLike | Sequence[str | os.PathLike], field: str | None = None) -> MeshSeries:
    """A :class:`MeshSeries` from a glob pattern or a list of mesh files."""
    if isinstance(paths, (str, os.PathLike)):
        p = os.fspath(paths)
        files = sorted(_glob.glob(p)) if any(ch in p for ch in "*?[") else [p]
        if not files:
            raise DataFileNotFound(f"{p}: no file matches this pattern")
        return MeshSeries(files, field, name=p)
    return MeshSeries([os.fspath(x) for x in paths], field)

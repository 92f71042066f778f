"""Time series: one source over many time steps.

A series is either a list (or glob pattern) of files, one step each, in any
supported format and all with the same grid, or one file holding a 4D array
(HDF5, Zarr, NIfTI 4D, ``.npy`` with a leading time axis).  Either way
:class:`Series` reads any sub-box of any step, like every source.
"""

from __future__ import annotations

import glob as _glob
import math
import os
from typing import Any, Sequence

import numpy as np

from ..errors import DataError, DataFileNotFound
from .base import Box, Source, check_box


class Series(Source):
    """Time steps of one grid; ``read(box, t)`` / ``read_brick(box, t)`` read step ``t``."""

    format = "series"

    def __init__(self, sources: Sequence[Source], name: str) -> None:
        if not sources:
            raise DataError(f"{name}: a time series needs at least one step")
        first = sources[0]
        self.steps: list[tuple[Source, int]] = []
        for src in sources:
            for what in ("dims", "dtype", "spacing", "direction"):
                if getattr(src, what) != getattr(first, what):
                    raise DataError(f"{src.path}: {what} {getattr(src, what)} differs from {getattr(first, what)} "
                                    f"of {first.path}, the first step of the series")
            self.steps += [(src, t) for t in range(src.n_steps)]
        super().__init__(name, first.dims, first.dtype, first.spacing, first.origin, len(self.steps))
        self.direction, self.modality = first.direction, first.modality

    def _read(self, box: Box, t: int) -> np.ndarray:
        src, k = self.steps[t]
        return src.read(box, k)

    def read_brick(self, box: Sequence[Sequence[int]] | None = None, t: int = 0) -> np.ndarray:
        b = check_box(box, self.dims, self.path)
        if not 0 <= int(t) < self.n_steps:
            raise DataError(f"{self.path}: time step {t} out of range (0..{self.n_steps - 1})")
        src, k = self.steps[int(t)]
        return src.read_brick(b, k)

    def step_path(self, t: int) -> str:
        return self.steps[t][0].path

    def _sampled(self, steps: int, voxels: int):
        """The finite voxels of up to ``steps`` steps evenly spread (always the
        first and the last), a strided subset of about ``voxels`` of each."""
        nx, ny, nz = self.dims
        stride = max(1, int(round((nx * ny * nz / voxels) ** (1 / 3))))
        picks = sorted({int(round(i * (self.n_steps - 1) / max(1, steps - 1))) for i in range(min(steps,
                                                                                                   self.n_steps))})
        for t in picks:
            src, k = self.steps[t]
            a = np.asarray(src.read(None, k)[::stride, ::stride, ::stride])
            yield a[np.isfinite(a)] if a.dtype.kind == "f" else a.ravel()

    def value_range(self, steps: int = 8, voxels: int = 1 << 22) -> tuple[float, float]:
        """Finite min/max over the series, sampled: up to ``steps`` steps evenly
        spread (always the first and the last) and, in each, a strided subset of
        about ``voxels`` voxels, so no step is read in full twice.  Values beyond
        the sampled range clamp to the transfer function's ends."""
        lo, hi = math.inf, -math.inf
        for a in self._sampled(steps, voxels):
            if a.size:
                lo, hi = min(lo, float(a.min())), max(hi, float(a.max()))
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise DataError(f"{self.path}: no finite value in the sampled steps")
        return lo, hi

    def histogram(self, bins: int, value_range: Sequence[float], steps: int = 8,
                  voxels: int = 1 << 22) -> np.ndarray:
        """Voxel counts over ``value_range``, sampled like :meth:`value_range`
        (for the data-aware default transfer function of the series)."""
        lo, hi = float(value_range[0]), float(value_range[1])
        out = np.zeros(bins, np.int64)
        for a in self._sampled(steps, voxels):
            out += np.histogram(a, bins, (lo, hi if hi > lo else lo + 1.0))[0]
        return out


def open_series(paths: str | os.PathLike | Sequence[str | os.PathLike], format: str | None = None,
                **options: Any) -> Series:
    """A :class:`Series` from a glob pattern, a list of files, or one 4D file."""
    from . import open_source
    if isinstance(paths, (str, os.PathLike)):
        p = os.fspath(paths)
        if any(ch in p for ch in "*?["):
            files = sorted(_glob.glob(p))
            if not files:
                raise DataFileNotFound(f"{p}: no file matches this pattern")
            name = p
        else:
            files = [p]
            name = p
    else:
        files = [os.fspath(x) for x in paths]
        name = files[0] + (f" (+{len(files) - 1} more)" if len(files) > 1 else "") if files else "series"
    return Series([open_source(f, format=format, **options) for f in files], name)


class ArraySeries(Source):
    """A series over an in-memory ``[t, z, y, x]`` array (e.g. a built-in dataset)."""

    format = "array-series"

    def __init__(self, array: np.ndarray, spacing=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0),
                 name: str = "array") -> None:
        a = np.asarray(array)
        if a.ndim != 4:
            raise DataError(f"{name}: a series array must be 4D [t, z, y, x], got shape {a.shape}")
        self.array = a
        nt, nz, ny, nx = a.shape
        super().__init__(name, (nx, ny, nz), a.dtype, spacing, origin, nt)

    def _read(self, box: Box, t: int) -> np.ndarray:
        (x0, x1), (y0, y1), (z0, z1) = box
        return self.array[t, z0:z1, y0:y1, x0:x1]

    def value_range(self, steps: int = 8, voxels: int = 1 << 22) -> tuple[float, float]:
        return Series.value_range(self, steps, voxels)  # type: ignore[arg-type]

    def histogram(self, bins: int, value_range: Sequence[float], steps: int = 8,
                  voxels: int = 1 << 22) -> np.ndarray:
        return Series.histogram(self, bins, value_range, steps, voxels)  # type: ignore[arg-type]

    def _sampled(self, steps: int, voxels: int):
        return Series._sampled(self, steps, voxels)  # type: ignore[arg-type]

    @property
    def steps(self):
        return [(self, t) for t in range(self.n_steps)]

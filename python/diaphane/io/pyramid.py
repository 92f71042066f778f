"""Multiresolution pyramids: coarser levels of a volume, written as an
OME-Zarr (NGFF 0.4) multiscale image and read back one level at a time.

Level ``k`` halves level ``k - 1`` along every axis (a partial block at an odd
end is reduced over the voxels it has), so level ``k`` has
``ceil(n / 2^k)`` voxels per axis, spacing ``2^k · s`` and, following the NGFF
convention for 2× averaging, its first voxel centre at ``origin + (2^k − 1)/2 · s``
(shared/DESIGN.md §6: its domain differs from level 0's by less than one
coarse voxel).  A coarse level keeps level 0's opacity reference length
``min(s)``, so it renders as opaque as the full level, with fewer samples.

The reduction is numpy's ``reduceat`` over pairs of planes, axis by axis:

* ``mean`` (the default): the average of each 2³ block, for composite
  rendering of smooth data (it keeps the mean density along a ray);
* ``max``: the maximum, for maximum-intensity projection and for thin bright
  structure (vessels, bone) that averaging would fade;
* ``min``: the minimum, for minimum-intensity projection.

NaN voxels are ignored by all three (a block of NaN only stays NaN).
"""

from __future__ import annotations

import os
import shutil
import warnings
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from ..errors import DataError, DataWarning
from ..model import orientation

#: the reductions :func:`reduce2` knows, and what each is for
REDUCTIONS = {
    "mean": "average of each 2x2x2 block (composite rendering of smooth data)",
    "max": "maximum of each block (maximum-intensity projection, thin bright structure)",
    "min": "minimum of each block (minimum-intensity projection)",
}

#: codecs of :func:`write_pyramid` (numcodecs, Zarr format 2)
CODECS = ("zstd", "blosc", "gzip", "none")

NGFF_VERSION = "0.4"


def _check_reduce(how: str) -> str:
    key = str(how).strip().lower()
    if key not in REDUCTIONS:
        raise DataError(f"unknown reduction {how!r}; choose one of {', '.join(REDUCTIONS)}")
    return key


def reduce2(a: np.ndarray, how: str = "mean") -> np.ndarray:
    """``a`` (indexed ``[z, y, x]``) halved along every axis by ``how`` over each
    2×2×2 block (a last partial block is reduced over what it holds); the dtype
    is kept (integer means are rounded)."""
    how = _check_reduce(how)
    a = np.asarray(a)
    if a.ndim != 3:
        raise DataError(f"reduce2 takes a 3D array [z, y, x], got shape {a.shape}")
    floating = a.dtype.kind == "f"
    nan = np.isnan(a) if floating else None
    if how in ("max", "min"):
        out = a
        if nan is not None and nan.any():
            out = np.where(nan, -np.inf if how == "max" else np.inf, a)
        ufunc = np.maximum if how == "max" else np.minimum
        for axis in range(3):
            out = ufunc.reduceat(out, np.arange(0, out.shape[axis], 2), axis=axis)
        if floating:
            out = np.where(np.isinf(out) & (np.sign(out) == (-1 if how == "max" else 1)), np.nan, out)
        return out.astype(a.dtype, copy=False)
    vals = np.where(nan, 0.0, a) if nan is not None else a
    total = vals.astype(np.float64)
    count = (~nan).astype(np.float64) if nan is not None else None
    for axis in range(3):
        idx = np.arange(0, total.shape[axis], 2)
        total = np.add.reduceat(total, idx, axis=axis)
        if count is not None:
            count = np.add.reduceat(count, idx, axis=axis)
    if count is None:
        per_axis = [np.minimum(2, n - 2 * np.arange((n + 1) // 2)) for n in a.shape]
        count = per_axis[0][:, None, None] * per_axis[1][None, :, None] * per_axis[2][None, None, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = total / count
    if floating:
        return mean.astype(a.dtype)
    info = np.iinfo(a.dtype)
    return np.clip(np.rint(mean), info.min, info.max).astype(a.dtype)


def level_dims(dims: Sequence[int], k: int) -> tuple[int, int, int]:
    """Voxels per axis of level ``k`` (halved ``k`` times, rounding up)."""
    out = [int(d) for d in dims]
    for _ in range(k):
        out = [(d + 1) // 2 for d in out]
    return tuple(out)  # type: ignore[return-value]


def level_geometry(spacing: Sequence[float], origin: Sequence[float], k: int,
                   direction: Any = None) -> tuple[tuple, tuple]:
    """(spacing, origin) of level ``k``: ``2^k · s`` and ``origin + (2^k − 1)/2 · s``,
    the offset along the index axes (turned by ``direction`` for an oriented volume)."""
    f = float(2 ** k)
    sp = tuple(float(s) * f for s in spacing)
    offset = np.array([0.5 * (f - 1.0) * float(s) for s in spacing])
    if not orientation.is_identity(direction):
        offset = orientation.matrix(direction) @ offset
    org = tuple(float(o) + float(d) for o, d in zip(origin, offset))
    return sp, org


def default_levels(dims: Sequence[int], smallest: int = 32) -> int:
    """Levels until the largest axis is at most ``smallest`` voxels (and every axis keeps 2)."""
    n = 1
    while max(level_dims(dims, n - 1)) > smallest and min(level_dims(dims, n)) >= 2:
        n += 1
    return n


# -- NGFF metadata ---------------------------------------------------------------------

@dataclass(frozen=True)
class LevelInfo:
    """One dataset of a multiscale image: its array path and its placement (x, y, z)."""

    path: str
    spacing: tuple[float, float, float]
    origin: tuple[float, float, float]


def multiscales(path: str, attrs: Any) -> list[LevelInfo] | None:
    """The levels of an NGFF multiscale image (0.4: ``multiscales`` in the
    attributes; 0.5: under ``ome``), finest first; None when there is none.
    The metadata is read as :mod:`.omezarr` reads it (one parser of NGFF)."""
    from .omezarr import multiscales_of, placement
    ms = multiscales_of(dict(attrs))
    if ms is None:
        return None
    out = [LevelInfo(*placed) for placed in placement(path, ms[0])]
    if not out:
        raise DataError(f"{path}: multiscales metadata lists no datasets")
    return out


def ngff_metadata(name: str, levels: Sequence[LevelInfo], time: bool, how: str) -> dict:
    """NGFF 0.4 ``multiscales`` attributes (axes ``[t,] z, y, x``)."""
    axes = ([{"name": "t", "type": "time"}] if time else []) + [
        {"name": n, "type": "space"} for n in ("z", "y", "x")]
    lead = [1.0] if time else []
    zero = [0.0] if time else []
    return {"multiscales": [{
        "version": NGFF_VERSION, "name": name, "axes": axes, "type": how,
        "metadata": {"method": f"numpy reduceat, {how} of each 2x2x2 block", "reduce": how},
        "datasets": [{"path": lv.path, "coordinateTransformations": [
            {"type": "scale", "scale": lead + list(lv.spacing[::-1])},
            {"type": "translation", "translation": zero + list(lv.origin[::-1])}]} for lv in levels],
    }]}


# -- writing ---------------------------------------------------------------------------

def _compressor(codec: str, level: int | None):
    import numcodecs
    key = str(codec).lower()
    if key == "zstd":
        return numcodecs.Zstd(level=3 if level is None else int(level))
    if key == "blosc":
        return numcodecs.Blosc(cname="zstd", clevel=5 if level is None else int(level),
                               shuffle=numcodecs.Blosc.SHUFFLE)
    if key == "gzip":
        return numcodecs.GZip(level=5 if level is None else int(level))
    if key == "none":
        return None
    raise DataError(f"unknown codec {codec!r}; choose one of {', '.join(CODECS)}")


def write_pyramid(source: Any, out: str, *, levels: int | None = None, reduce: str = "mean",
                  chunks: int = 64, codec: str = "zstd", codec_level: int | None = None,
                  overwrite: bool = False, progress=None) -> list[LevelInfo]:
    """Write ``source`` (a :class:`~diaphane.Volume` or a source, one or more time
    steps) and its coarser levels to the Zarr store ``out`` as an NGFF 0.4
    multiscale image (arrays ``0``, ``1``, ...; Zarr format 2, ``codec`` chunks of
    ``chunks``³ voxels).  Every level is written in slabs of planes, so memory
    stays about two slabs whatever the size.  Returns the levels written."""
    from .._optional import require
    zarr = require("zarr", "writing a pyramid (OME-Zarr)")
    from ..model.volume import Volume
    how = _check_reduce(reduce)
    compressor = _compressor(codec, codec_level)
    if int(chunks) < 2:
        raise DataError(f"chunks must be at least 2 voxels, got {chunks!r}")
    chunks = int(chunks)
    dims = tuple(int(d) for d in source.dims)
    n_steps = 1 if isinstance(source, Volume) else int(getattr(source, "n_steps", 1))
    n_levels = default_levels(dims) if levels is None else int(levels)
    if n_levels < 1 or min(level_dims(dims, n_levels - 1)) < 2:
        raise DataError(f"{out}: {levels} levels do not fit dims {dims} (every axis of the coarsest "
                        f"level needs 2 voxels; at most {default_levels(dims, 1)})")
    if os.path.exists(out):
        if not overwrite:
            raise DataError(f"{out}: already exists (give overwrite=True / --overwrite to replace it)")
        shutil.rmtree(out) if os.path.isdir(out) else os.remove(out)
    direction = getattr(source, "direction", None)
    if not orientation.is_identity(direction):
        warnings.warn(f"{out}: NGFF 0.4 has no rotation; the volume's direction "
                      f"({orientation.describe(direction)}) is kept in the store's 'diaphane' attributes, which "
                      f"diaphane reads and other NGFF readers ignore", DataWarning, stacklevel=2)
    group = zarr.open_group(out, mode="w", zarr_format=2)
    spacing, origin = tuple(source.spacing), tuple(source.origin)
    dtype = np.dtype(source.dtype)
    infos: list[LevelInfo] = []
    arrays = []
    for k in range(n_levels):
        nx, ny, nz = level_dims(dims, k)
        shape = (nz, ny, nx) if n_steps == 1 else (n_steps, nz, ny, nx)
        ch = tuple(min(chunks, s) for s in shape[-3:])
        arrays.append(group.create_array(str(k), shape=shape, chunks=((1,) if n_steps > 1 else ()) + ch,
                                         dtype=dtype, compressors=compressor, fill_value=0))
        sp, org = level_geometry(spacing, origin, k, direction)
        infos.append(LevelInfo(str(k), sp, org))
    slab = 2 * chunks
    for t in range(n_steps):
        _copy_level0(source, arrays[0], t, n_steps, slab)
        for k in range(1, n_levels):
            _reduce_level(arrays[k - 1], arrays[k], t, n_steps, slab, how)
            if progress is not None:
                progress(t, k)
    name = os.path.basename(str(getattr(source, "path", None) or getattr(source, "name", None) or "volume"))
    group.attrs.update(ngff_metadata(name, infos, n_steps > 1, how))
    if not orientation.is_identity(direction):
        group.attrs["diaphane"] = {"direction": [list(map(float, row)) for row in orientation.matrix(direction)]}
    return infos


def _copy_level0(source: Any, dst, t: int, n_steps: int, slab: int) -> None:
    from ..model.volume import Volume
    nx, ny, nz = source.dims
    for z0 in range(0, nz, slab):
        z1 = min(nz, z0 + slab)
        if isinstance(source, Volume):
            block = np.asarray(source.array[z0:z1])
        else:
            block = source.read_brick(((0, nx), (0, ny), (z0, z1)), t)
        if n_steps == 1:
            dst[z0:z1] = block
        else:
            dst[t, z0:z1] = block


def _reduce_level(src, dst, t: int, n_steps: int, slab: int, how: str) -> None:
    nz = src.shape[-3]
    for z0 in range(0, nz, slab):
        z1 = min(nz, z0 + slab)
        block = src[z0:z1] if n_steps == 1 else src[t, z0:z1]
        small = reduce2(np.asarray(block), how)
        if n_steps == 1:
            dst[z0 // 2:z0 // 2 + small.shape[0]] = small
        else:
            dst[t, z0 // 2:z0 // 2 + small.shape[0]] = small


# -- the levels a driver can render --------------------------------------------------------

class Levels:
    """The levels of the data a driver renders, relative to it: level 0 is the
    data itself, level ``k`` the ``k``-th coarser one.

    For an NGFF store the levels are its datasets (read like any Zarr array);
    for an in-memory :class:`~diaphane.Volume` they are computed from it on first
    use (``mean``) and kept.  Anything else has level 0 only.
    """

    def __init__(self, base: Any) -> None:
        import threading
        from ..model.volume import Volume
        self.base = base
        self._made: dict[int, Any] = {0: base}
        self._lock = threading.RLock()
        store = base if getattr(base, "pyramid", None) is not None else getattr(base, "source", None)
        if store is not None and getattr(store, "pyramid", None) is not None:
            self.kind, self.store = "store", store
            self.count = len(store.pyramid) - store.level
        elif isinstance(base, Volume):
            self.kind, self.store = "memory", None
            self.count = default_levels(base.dims, 8)
        else:
            self.kind, self.store = "none", None
            self.count = 1

    def check(self, k: int) -> int:
        k = int(k)
        if not 0 <= k < self.count:
            raise DataError(f"level {k} out of range: the data has levels 0..{self.count - 1}"
                            + ("" if self.count > 1 else " (write a pyramid with `diaphane pyramid`)"))
        return k

    def get(self, k: int) -> Any:
        """Level ``k``: a source (store) or a :class:`~diaphane.Volume` (in memory)."""
        k = self.check(k)
        with self._lock:
            got = self._made.get(k)
            if got is None:
                if self.kind == "store":
                    got = self.store.at_level(self.store.level + k)
                else:
                    from ..model.volume import Volume
                    finer = self.get(k - 1)
                    sp, _ = level_geometry(self.base.spacing, self.base.origin, k)
                    # the first voxel centre moves (2^k - 1)/2 voxels along the index axes, in world space
                    shift = 0.5 * (2.0 ** k - 1.0) * np.asarray(self.base.spacing, np.float64)
                    org = tuple(np.asarray(self.base.origin, np.float64)
                                + np.asarray(self.base.direction, np.float64) @ shift)
                    got = Volume(reduce2(finer.array, "mean"), sp, org, self.base.direction,
                                 name=f"{self.base.name or 'volume'} level {k}", opacity_unit=unit_of(self.base),
                                 modality=getattr(self.base, "modality", None))
                self._made[k] = got
            return got


def unit_of(data: Any) -> float:
    """The opacity reference length of ``data``: its own, or ``min(spacing)``."""
    unit = getattr(data, "opacity_unit", None)
    return float(unit) if unit is not None else float(min(data.spacing))


def levels_of(data: Any) -> Levels:
    """The levels of ``data`` (cached on a :class:`~diaphane.Volume`, so that every
    thread rank of a run shares one copy)."""
    got = getattr(data, "_levels", None)
    if got is None:
        got = Levels(data)
        try:
            data._levels = got
        except AttributeError:
            pass
    return got


def level_volume(data: Any, k: int, t: int = 0) -> Any:
    """Level ``k`` of ``data`` at time step ``t`` as a :class:`~diaphane.Volume`
    (``data`` itself for level 0)."""
    if not k:
        return data
    got = levels_of(data).get(k)
    return got if not hasattr(got, "read_brick") else got.volume(t)

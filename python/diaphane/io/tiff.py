"""TIFF stacks and folders of 2D TIFF slices, through tifffile.

A file's first series is the volume: its axes (tifffile's letters) must
hold ``YX`` and one of ``Z``/``Q``/``I`` (the slices); ``T`` gives time
steps and ``C`` channels (``channel=`` picks one; ``S`` samples, i.e. RGB, are
refused).  A folder holds one 2D grey-scale image per slice, all of one size
and type, sorted by name (natural order: ``slice2`` before ``slice10``).

Voxel size: OME-TIFF ``PhysicalSizeX/Y/Z``, else ImageJ's ``spacing`` (z)
with the X/YResolution tags (pixels per unit: the size is their inverse),
else 1.  Reads decode only the pages (slices) of the box.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import xml.etree.ElementTree as ET
from typing import Any

import numpy as np

from ..errors import DataError
from ._common import ReaderSource, check_dims, check_dtype, need, require_file, to_native

EXTENSIONS = (".tif", ".tiff", ".ome.tif", ".ome.tiff")
SLICE_AXES = "ZQI"


def _natural(name: str):
    return [int(p) if p.isdigit() else p.lower() for p in re.split(r"(\d+)", name)]


def is_tiff_folder(path: str) -> bool:
    names = [n for n in os.listdir(path) if n.lower().endswith((".tif", ".tiff"))]
    return len(names) >= 2


@contextlib.contextmanager
def _quiet():
    """tifffile logs what it finds odd in a file to stderr; the errors here say it once."""
    log = logging.getLogger("tifffile")
    level = log.level
    log.setLevel(logging.CRITICAL + 1)
    try:
        yield
    finally:
        log.setLevel(level)


def _open(path: str):
    tifffile = need("tifffile", "TIFF")
    try:
        with _quiet():
            return tifffile.TiffFile(path)
    except Exception as exc:  # tifffile raises many types for a broken file
        raise DataError(f"{path}: not a readable TIFF file: {exc}") from None


def _resolution(page, tag: str) -> float | None:
    t = page.tags.get(tag)
    if t is None:
        return None
    v = t.value
    try:
        num, den = (v if isinstance(v, tuple) else (v, 1))
        ppu = float(num) / float(den)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return 1.0 / ppu if ppu > 0 and np.isfinite(ppu) else None


def _voxel_size(tif) -> list[float]:
    """(x, y, z) from OME metadata, else ImageJ's, else ones."""
    if tif.is_ome and tif.ome_metadata:
        try:
            root = ET.fromstring(tif.ome_metadata)
            px = next(e for e in root.iter() if e.tag.endswith("Pixels"))
            vals = [px.get(f"PhysicalSize{a}") for a in "XYZ"]
            if any(v is not None for v in vals):
                return [float(v) if v is not None else 1.0 for v in vals]
        except (ET.ParseError, StopIteration, ValueError):
            pass
    page = tif.pages.first if hasattr(tif.pages, "first") else tif.pages[0]
    sx, sy = _resolution(page, "XResolution"), _resolution(page, "YResolution")
    sz = None
    ij = tif.imagej_metadata if tif.is_imagej else None
    if ij:
        try:
            sz = float(ij.get("spacing")) if ij.get("spacing") is not None else None
        except (TypeError, ValueError):
            sz = None
    if sx is None and sy is None and sz is None:
        return [1.0, 1.0, 1.0]
    return [sx or 1.0, sy or sx or 1.0, sz or 1.0]


class TiffSource(ReaderSource):
    """A multi-page TIFF stack, or a folder of 2D TIFF slices.

    Parameters
    ----------
    path : str
        The file, or the folder of slices.
    channel : int, optional
        The channel of a multi-channel stack.
    spacing, origin : (x, y, z), optional
        Override the metadata.
    """

    format = "tiff"

    def __init__(self, path: str, *, channel: Any = None, spacing: Any = None, origin: Any = None) -> None:
        need("tifffile", "TIFF")
        path = os.fspath(path)
        self.channel = None
        if os.path.isdir(path):
            self._init_folder(path, spacing, origin)
        else:
            self._init_file(require_file(path), channel, spacing, origin)
        #: pages (2D slices) decoded by reads, for tests: a box decodes only its slices
        self.fetched = 0

    def _init_folder(self, path: str, spacing, origin) -> None:
        names = sorted((n for n in os.listdir(path) if n.lower().endswith((".tif", ".tiff"))), key=_natural)
        if len(names) < 2:
            raise DataError(f"{path}: a folder of TIFF slices needs at least 2 files, found {len(names)}")
        files = [os.path.join(path, n) for n in names]
        with _open(files[0]) as tif, _quiet():
            s = tif.series[0]
            shape, dt, size = tuple(s.shape), np.dtype(s.dtype), _voxel_size(tif)
        if len(shape) != 2:
            raise DataError(f"{files[0]}: a slice must be a 2D grey-scale image, got shape {shape} ({s.axes})")
        check_dtype(files[0], dt)
        dims, _ = check_dims(path, [shape[1], shape[0], len(files)])
        super().__init__(path, dims, dt, size, (0.0, 0.0, 0.0), 1, spacing_override=spacing,
                         origin_override=origin, info={"files": len(files), "first": names[0]})
        self._files, self._layout = files, None

    def _init_file(self, path: str, channel, spacing, origin) -> None:
        with _open(path) as tif, _quiet():
            if not tif.series:
                raise DataError(f"{path}: the TIFF file holds no image")
            s = tif.series[0]
            axes, shape, dt = s.axes, tuple(s.shape), np.dtype(s.dtype)
            size = _voxel_size(tif)
            n_pages = len(s.pages) if hasattr(s, "pages") else 0
        if "S" in axes:
            raise DataError(f"{path}: unsupported dtype: {axes} has samples per pixel (RGB); only grey-scale")
        zs = [a for a in axes if a in SLICE_AXES]
        if not axes.endswith("YX") or len(zs) != 1 or set(axes) - set("TCYX" + SLICE_AXES) or \
                len(axes) != len(set(axes)):
            raise DataError(f"{path}: wrong number of dims: a TIFF volume needs slices (Z) of YX images, "
                            f"got axes {axes} shape {shape}")
        check_dtype(path, dt)
        ax = dict(zip(axes, shape))
        dims, _ = check_dims(path, [ax["X"], ax["Y"], ax[zs[0]]])
        n_steps, n_channels = ax.get("T", 1), ax.get("C", 1)
        lead = [a for a in axes[:-2]]
        if int(np.prod([ax[a] for a in lead])) != n_pages:
            raise DataError(f"{path}: the series has {n_pages} pages but its axes {axes} {shape} need "
                            f"{int(np.prod([ax[a] for a in lead]))}")
        if channel is not None:
            try:
                channel = int(channel)
            except (TypeError, ValueError):
                raise DataError(f"{path}: channel must be an integer, got {channel!r}") from None
            if not 0 <= channel < n_channels:
                raise DataError(f"{path}: no channel {channel}: the stack has {n_channels} channel(s)")
        super().__init__(path, dims, dt, size, (0.0, 0.0, 0.0), n_steps, spacing_override=spacing,
                         origin_override=origin, info={"axes": axes, "pages": n_pages, "channels": n_channels})
        self.channel, self.n_channels = channel, n_channels
        self._files = None
        self._layout = (lead, [ax[a] for a in lead], zs[0])

    def _page_index(self, t: int, k: int, c: int) -> int:
        lead, sizes, z = self._layout
        pick = {"T": t, "C": c, z: k}
        return int(np.ravel_multi_index([pick[a] for a in lead], sizes))

    def read_channels(self, box=None, t: int = 0) -> np.ndarray:
        """Every channel of a box, ``[c, z, y, x]``."""
        from ._common import box_nbytes, guard_memory
        from .base import check_box, library_errors
        b = check_box(box, self.dims, self.path)
        n = getattr(self, "n_channels", 1)
        guard_memory(self.path, box_nbytes(b, self.dtype) * n, f"reading box {b} of every channel")
        with library_errors(self.path, "TIFF file"):
            return np.stack([self._pages(b, t, c) for c in range(n)])

    def _read(self, box, t):
        if getattr(self, "n_channels", 1) > 1 and self.channel is None:
            raise DataError(f"{self.path}: the stack has {self.n_channels} channels; choose one with channel= "
                            "(or render them all with --channel-tf)")
        return self._pages(box, t, self.channel or 0)

    def _pages(self, box, t: int, c: int) -> np.ndarray:
        (x0, x1), (y0, y1), (z0, z1) = box
        out = np.empty((z1 - z0, y1 - y0, x1 - x0), self.dtype)
        if self._files is not None:
            tifffile = need("tifffile", "TIFF")
            for k in range(z0, z1):
                try:
                    with _quiet():
                        img = tifffile.imread(self._files[k])
                except Exception as exc:
                    raise DataError(f"{self._files[k]}: not a readable TIFF slice: {exc}") from None
                if img.shape != (self.dims[1], self.dims[0]) or img.dtype != self.dtype:
                    raise DataError(f"{self._files[k]}: slice {img.shape} {img.dtype} differs from the first "
                                    f"({self.dims[1]}, {self.dims[0]}) {self.dtype}")
                out[k - z0] = img[y0:y1, x0:x1]
                self.fetched += 1
            return out
        with _open(self.path) as tif, _quiet():
            pages = tif.series[0].pages
            for k in range(z0, z1):
                try:
                    img = pages[self._page_index(t, k, c)].asarray()
                except Exception as exc:
                    raise DataError(f"{self.path}: cannot decode slice {k}: {exc}") from None
                out[k - z0] = to_native(np.asarray(img))[y0:y1, x0:x1]
                self.fetched += 1
        return out

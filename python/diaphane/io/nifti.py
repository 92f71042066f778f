"""NIfTI-1/2 files (``.nii``, ``.nii.gz``), header parsed by nibabel.

nibabel indexes ``(x, y, z[, t])``; the file stores x fastest, so the data are
the C-order array ``[t, z, y, x]``.  The geometry is the sform affine, else
the qform (nibabel's best affine), in NIfTI's RAS+ world: spacing is the
length of its columns, the origin its translation, the orientation its
normalised columns (flips such as the usual radiological ``-x``, permutations
and rotations are rendered as they are; shear is refused).  The modality is
taken from the description field when it names CT or MR.  A fourth axis
gives time steps; trailing axes of size 1 are dropped.

The header's ``scl_slope`` / ``scl_inter`` are applied as nibabel does
(``np.asanyarray(img.dataobj)``); scaled data come out as float32.

Uncompressed ``.nii`` files are memory-mapped at ``vox_offset`` (scaled ones
are mapped and each box read is scaled).  ``.nii.gz`` boxes are read by
slicing ``img.dataobj``, which streams the gzip data: memory is about the box.
"""

from __future__ import annotations

import os
import re
from typing import Any

import numpy as np

from ..errors import DataError
from ..model.orientation import from_axes
from ._common import (MappedSource, check_deflate_size, check_dtype, check_file_size,
                      data_nbytes, dims_from_shape, is_gzip, need, require_file, to_native)


def _text(value: Any) -> str:
    try:
        raw = np.asarray(value).item()
    except (ValueError, TypeError):
        return ""
    return (raw.decode("latin-1") if isinstance(raw, bytes) else str(raw)).strip("\0 ")


def _modality(description: str) -> str | None:
    """"CT" or "MR" when the description names one (as scanners' converters write it)."""
    for name, pattern in (("CT", r"\bCT\b"), ("MR", r"\b(MR|MRI|T1|T2|FLAIR)\b")):
        if re.search(pattern, description, re.IGNORECASE if name == "MR" else 0):
            return name
    return None


def _load(path: str):
    nib = need("nibabel", "NIfTI")
    try:
        return nib.load(path)
    except Exception as exc:  # nibabel raises many types for a broken header
        raise DataError(f"{path}: not a readable NIfTI file: {exc}") from None


class NiftiSource(MappedSource):
    """A NIfTI image.

    Parameters
    ----------
    path : str
    spacing, origin : (x, y, z), optional
        Override the zooms and the affine's translation.

    Raises
    ------
    DataFileNotFound
        The file does not exist.
    DataError
        Unreadable header, unsupported dtype (complex, RGB), a shape that is
        not 3D or 4D, zero or absurd dims, or a file size that does not match.
    """

    format = "nifti"

    def __init__(self, path: str, *, spacing: Any = None, origin: Any = None) -> None:
        path = os.fspath(path)
        require_file(path)
        img = _load(path)
        hdr = img.header
        shape = tuple(int(s) for s in img.shape)
        while len(shape) > 3 and shape[-1] == 1:
            shape = shape[:-1]
        if len(shape) not in (3, 4):
            raise DataError(f"{path}: wrong number of dims: expected a 3D or 4D NIfTI image "
                            f"(x, y, z[, t]), got shape {shape}")
        file_dt = check_dtype(path, np.dtype(hdr.get_data_dtype()))
        dims, n_steps = dims_from_shape(path, shape[::-1])
        slope, inter = float(img.dataobj.slope), float(img.dataobj.inter)
        self._scale = None if (slope, inter) == (1.0, 0.0) else (slope, inter)
        out_dt = np.dtype(np.float32) if self._scale else file_dt
        offset = int(img.dataobj.offset)
        nbytes = data_nbytes(dims, n_steps, file_dt)
        size = os.path.getsize(path)
        self._compressed = is_gzip(path)
        if self._compressed:
            check_deflate_size(path, nbytes, size)
        else:
            check_file_size(path, size, offset + nbytes,
                            f"vox_offset {offset} + shape {shape} x {file_dt.name}")
        affine = np.asarray(img.affine, dtype=np.float64)
        if not np.all(np.isfinite(affine)):
            raise DataError(f"{path}: the NIfTI affine is not finite: {affine[:3].tolist()}")
        spacing_h, _ = from_axes(path, affine[:3, :3])
        descrip = _text(hdr.get("descrip"))
        super().__init__(path, dims, out_dt, spacing_h, affine[:3, 3], n_steps,
                         spacing_override=spacing, origin_override=origin, axes=affine[:3, :3],
                         info={"file_dtype": str(file_dt), "scaling": self._scale,
                               "compressed": self._compressed, "description": descrip},
                         modality=_modality(descrip))
        self._ndim = len(img.shape)
        if not self._compressed:
            nx, ny, nz = dims
            self._set_map(path, file_dt, offset,
                          (n_steps, nz, ny, nx) if n_steps > 1 else (nz, ny, nx))
            self.memory_mapped = file_dt.isnative and self._scale is None

    def _read(self, box, t):
        if not self._compressed:
            arr = super()._read(box, t)
            if self._scale is not None:
                slope, inter = self._scale
                arr = arr.astype(np.float32) * np.float32(slope) + np.float32(inter)
            return arr
        (x0, x1), (y0, y1), (z0, z1) = box
        index = (slice(x0, x1), slice(y0, y1), slice(z0, z1))
        if self._ndim > 3:
            index += (t,) + (0,) * (self._ndim - 4)
        img = self._cache.get("img")
        if img is None:
            img = self._cache["img"] = _load(self.path)
        try:
            xyz = np.asarray(img.dataobj[index])  # scaled by nibabel, streamed from the gzip
        except (EOFError, OSError, ValueError) as exc:
            raise DataError(f"{self.path}: compressed data are truncated or corrupt: "
                            f"{exc}") from None
        return np.ascontiguousarray(to_native(xyz.transpose(2, 1, 0)).astype(self.dtype,
                                                                            copy=False))

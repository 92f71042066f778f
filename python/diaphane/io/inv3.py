"""InVesalius 3 projects (``.inv3``).

An ``.inv3`` file is a gzip-compressed tar holding ``main.plist`` (read with
:mod:`plistlib`) and the raw image ``matrix.dat``.  The plist's ``matrix``
entry gives ``dtype``, ``shape`` (z, y, x) and ``filename``; ``spacing`` gives
(x, y, z).  InVesalius stores no origin: (0, 0, 0) unless given.  The matrix is
little-endian, x fastest.

The archive must be decompressed to reach the matrix: it is read once, fully,
on the first read (refused when larger than physical memory) and kept.
"""

from __future__ import annotations

import os
import plistlib
import posixpath
import tarfile
from typing import Any

import numpy as np

from ..errors import DataError
from ._common import (ReaderSource, check_file_size, data_nbytes, dims_from_shape, guard_memory,
                      parse_dtype, require_file)


class Inv3Source(ReaderSource):
    """The image of an InVesalius project.

    Parameters
    ----------
    path : str
    spacing, origin : (x, y, z), optional
        Override the project's spacing and the zero origin.
    """

    format = "inv3"

    def __init__(self, path: str, *, spacing: Any = None, origin: Any = None) -> None:
        path = os.fspath(path)
        require_file(path)
        try:
            with tarfile.open(path, "r:*") as tar:
                members = tar.getmembers()
                plists = [m for m in members if posixpath.basename(m.name) == "main.plist"]
                main = plistlib.loads(tar.extractfile(plists[0]).read()) if plists else None
        except Exception as exc:  # tarfile, gzip, zlib and plist parsers raise many types
            raise DataError(f"{path}: not a readable InVesalius project: {exc}") from None
        if not isinstance(main, dict):
            raise DataError(f"{path}: not an InVesalius project (no main.plist dictionary)")
        matrix = main.get("matrix")
        if not isinstance(matrix, dict) or not {"dtype", "shape", "filename"} <= set(matrix):
            raise DataError(f"{path}: main.plist has no 'matrix' entry with dtype, shape and "
                            "filename")
        dt = parse_dtype(path, matrix["dtype"], "little")
        shape = matrix["shape"]
        if not isinstance(shape, (list, tuple)) or len(shape) != 3:
            raise DataError(f"{path}: wrong number of dims: the matrix shape must be (z, y, x), "
                            f"got {shape!r}")
        dims, _ = dims_from_shape(path, shape)
        name = posixpath.join(posixpath.dirname(plists[0].name), matrix["filename"])
        member = next((m for m in members if m.name == name), None)
        if member is None:
            raise DataError(f"{path}: the archive has no {name} (named by main.plist)")
        nbytes = data_nbytes(dims, 1, dt)
        check_file_size(f"{path}:{name}", member.size, nbytes,
                        f"shape {tuple(shape)} x {dt.name}")
        guard_memory(path, nbytes, "decompressing the matrix")
        super().__init__(path, dims, dt, main.get("spacing", (1.0, 1.0, 1.0)), (0.0, 0.0, 0.0),
                         1, spacing_override=spacing, origin_override=origin,
                         info={"modality": main.get("modality"), "name": main.get("name"),
                               "matrix": name})
        self._member, self._file_dtype = name, dt

    def _whole(self) -> np.ndarray:
        arr = self._cache.get("data")
        if arr is None:
            with tarfile.open(self.path, "r:*") as tar:
                data = tar.extractfile(self._member).read()
            nx, ny, nz = self.dims
            arr = np.frombuffer(data, dtype=self._file_dtype).reshape(nz, ny, nx)
            arr = arr.astype(self.dtype) if not self._file_dtype.isnative else arr
            self._cache["data"] = arr
        return arr

    def _read(self, box, t):
        (x0, x1), (y0, y1), (z0, z1) = box
        return self._whole()[z0:z1, y0:y1, x0:x1]

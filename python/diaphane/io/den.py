"""VolPack density files (``.den``).

A 62-byte header of 29 int16 then one int32, in either byte order (the first
int16, the version, is 1 in the file's order); int16 fields 25-27 are the x,
y, z sizes of the map and the int32 at byte 58 its voxel count.  Then uint8
voxels, x fastest, memory-mapped.  The format stores no spacing: (1, 1, 1)
unless given.
"""

from __future__ import annotations

import os
import struct
from typing import Any

import numpy as np

from ..errors import DataError
from ._common import MappedSource, check_dims, check_file_size, require_file

HEADER_BYTES = 62


class DenSource(MappedSource):
    """A VolPack ``.den`` volume (uint8), memory-mapped.

    Parameters
    ----------
    path : str
    spacing, origin : (x, y, z), optional
        Default (1, 1, 1) and (0, 0, 0).
    """

    format = "den"

    def __init__(self, path: str, *, spacing: Any = None, origin: Any = None) -> None:
        path = os.fspath(path)
        require_file(path)
        with open(path, "rb") as f:
            head = f.read(HEADER_BYTES)
        if len(head) < HEADER_BYTES:
            raise DataError(f"{path}: file size does not match the header: the file has "
                            f"{len(head)} bytes, less than the {HEADER_BYTES}-byte .den header")
        for order in "<>":
            fields = struct.unpack(order + "29hi", head)
            if fields[0] == 1:
                break
        else:
            raise DataError(f"{path}: not a VolPack .den file (version field is not 1)")
        dims, _ = check_dims(path, fields[25:28], "map sizes")
        count = fields[29]
        if count != dims[0] * dims[1] * dims[2]:
            raise DataError(f"{path}: inconsistent .den header: voxel count {count} is not "
                            f"{dims[0]} x {dims[1]} x {dims[2]}")
        check_file_size(path, os.path.getsize(path), HEADER_BYTES + count,
                        f"the {HEADER_BYTES}-byte header + {dims[0]} x {dims[1]} x {dims[2]} "
                        "uint8 voxels")
        super().__init__(path, dims, np.uint8, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), 1,
                         spacing_override=spacing, origin_override=origin,
                         info={"byte_order": "little" if order == "<" else "big"})
        self._set_map(path, np.dtype(np.uint8), HEADER_BYTES, dims[::-1])

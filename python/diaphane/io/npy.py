"""NumPy ``.npy`` files, memory-mapped.

The array is ``[z, y, x]`` or ``[t, z, y, x]`` (leading time axis).  Spacing and
origin default to (1, 1, 1) and (0, 0, 0); an optional sidecar ``NAME.json``
beside the file may give ``spacing`` and ``origin`` (x, y, z); options override
both.  The header is parsed and checked against the file size before the file
is mapped, so a corrupt header fails at once.
"""

from __future__ import annotations

import os
import tokenize
from typing import Any

import numpy as np

from ..errors import DataError
from ._common import (MappedSource, check_dtype, check_file_size, data_nbytes, dims_from_shape,
                      read_sidecar, require_file, sidecar_path)


def read_npy_header(path: str) -> tuple[tuple[int, ...], bool, np.dtype, int]:
    """``(shape, fortran_order, dtype, data_offset)`` of a ``.npy`` file, without its data."""
    fmt = np.lib.format
    try:
        with open(path, "rb") as f:
            version = fmt.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = fmt.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, fortran, dtype = fmt.read_array_header_2_0(f)
            else:
                shape, fortran, dtype = fmt._read_array_header(f, version)
            offset = f.tell()
    except (ValueError, SyntaxError, TypeError, EOFError, tokenize.TokenError) as exc:
        # a damaged header dict reaches numpy's literal parser, which may fail in the tokenizer
        raise DataError(f"{path}: not a valid .npy file: {exc}") from None
    return tuple(shape), bool(fortran), np.dtype(dtype), offset


class NpySource(MappedSource):
    """A ``.npy`` array, memory-mapped.

    Parameters
    ----------
    path : str
    spacing, origin : (x, y, z), optional
        Override the sidecar (or the defaults).

    Notes
    -----
    A Fortran-ordered file (``fortran_order: True``) is mapped as it is: reads
    are views indexed ``[z, y, x]`` whose fastest axis in memory is z.
    """

    format = "npy"

    def __init__(self, path: str, *, spacing: Any = None, origin: Any = None) -> None:
        path = os.fspath(path)
        require_file(path)
        shape, fortran, dtype, offset = read_npy_header(path)
        check_dtype(path, dtype)
        dims, n_steps = dims_from_shape(path, shape)
        check_file_size(path, os.path.getsize(path), offset + data_nbytes(dims, n_steps, dtype),
                        f"the header's {offset} bytes + shape {shape} x {dtype.name}")
        side = sidecar_path(path)
        meta = read_sidecar(side, ("spacing", "origin")) if os.path.isfile(side) else {}
        super().__init__(path, dims, dtype, meta.get("spacing", (1.0, 1.0, 1.0)),
                         meta.get("origin", (0.0, 0.0, 0.0)), n_steps,
                         spacing_override=spacing, origin_override=origin,
                         info={"fortran_order": fortran})
        self._set_map(path, dtype, offset, shape, order="F" if fortran else "C")

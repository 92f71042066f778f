"""Raw voxel files described by a JSON sidecar or by options.

``NAME.raw`` holds the voxels with x fastest (C order ``[z, y, x]``, or
``[t, z, y, x]`` for a series) after ``offset`` header bytes.  ``NAME.json``
beside it describes them::

    {"dims": [256, 256, 108], "dtype": "int16", "spacing": [0.957, 0.957, 1.5],
     "origin": [0, 0, 0], "byte_order": "little", "offset": 0}

``dims`` is ``[x, y, z]`` or ``[x, y, z, t]``; only ``dims`` and ``dtype`` are
required.  The same keys given as options override the sidecar, and with
``dims`` and ``dtype`` given no sidecar is needed.

Byte order: data in the native order are memory-mapped and every read is a
view of the map.  Data in the other order are converted box by box as they
are read (a rank copies only its brick); the whole-volume path therefore holds
a converted copy in memory rather than a map.
"""

from __future__ import annotations

import os
from typing import Any

from ..errors import DataError
from ._common import (MappedSource, check_dims, check_file_size, data_nbytes, parse_dtype,
                      read_sidecar, require_file, sidecar_path)

#: keys of the JSON sidecar (and the options that override them)
SIDECAR_KEYS = ("dims", "dtype", "spacing", "origin", "byte_order", "offset")


class RawSource(MappedSource):
    """A raw voxel file, memory-mapped.

    Parameters
    ----------
    path : str
        The ``.raw`` file (any extension works with ``format="raw"``).
    dims : [x, y, z] or [x, y, z, t], optional
        Sizes; required unless the sidecar gives them.
    dtype : str, optional
        ``"uint8"``, ``"uint16"``, ``"int16"``, ``"float32"``, ... ; required
        unless the sidecar gives it.
    spacing, origin : (x, y, z), optional
        Default (1, 1, 1) and (0, 0, 0).
    byte_order : {"little", "big"}, optional
        Byte order of the file; default native.
    offset : int, optional
        Header bytes to skip before the voxels; default 0.

    Raises
    ------
    DataFileNotFound
        The file does not exist.
    DataError
        Missing or invalid dims/dtype, or a file size that does not match
        ``offset + dims x dtype``.
    """

    format = "raw"

    def __init__(self, path: str, *, dims: Any = None, dtype: Any = None, spacing: Any = None,
                 origin: Any = None, byte_order: str | None = None, offset: Any = None) -> None:
        path = os.fspath(path)
        require_file(path)
        side = sidecar_path(path)
        meta = read_sidecar(side, SIDECAR_KEYS) if side != path and os.path.isfile(side) else {}
        given = {"dims": dims, "dtype": dtype, "spacing": spacing, "origin": origin,
                 "byte_order": byte_order, "offset": offset}
        meta.update({k: v for k, v in given.items() if v is not None})
        for key in ("dims", "dtype"):
            if key not in meta:
                raise DataError(f"{path}: no {key} for a raw file: give {key}= (--{key}) or write it "
                                f"in the sidecar {side}")
        dims3, n_steps = check_dims(path, meta["dims"])
        dt = parse_dtype(path, meta["dtype"], meta.get("byte_order"))
        skip = meta.get("offset", 0)
        if isinstance(skip, bool) or not isinstance(skip, int) or skip < 0:
            raise DataError(f"{path}: offset must be a non-negative integer, got {skip!r}")
        nbytes = data_nbytes(dims3, n_steps, dt)
        shown = "(" + ", ".join(str(d) for d in (*dims3, n_steps)[:3 + (n_steps > 1)]) + ")"
        check_file_size(path, os.path.getsize(path), skip + nbytes,
                        f"offset {skip} + dims {shown} x {dt.name}")
        super().__init__(path, dims3, dt, meta.get("spacing", (1.0, 1.0, 1.0)),
                         meta.get("origin", (0.0, 0.0, 0.0)), n_steps,
                         info={"sidecar": side if os.path.isfile(side) else None})
        nx, ny, nz = dims3
        self._set_map(path, dt, skip, (n_steps, nz, ny, nx) if n_steps > 1 else (nz, ny, nx))

"""NRRD files (``.nrrd`` attached, ``.nhdr`` detached), header parsed by pynrrd.

NRRD lists axes fastest first, so ``sizes: nx ny nz [nt]`` is the C-order array
``[t, z, y, x]``.  Spacing is the length of each spatial axis' ``space
directions`` vector (or ``spacings``), the origin is ``space origin``, the
orientation the normalised space directions; a ``space`` of
left-posterior-superior (LPS) or left-anterior-superior is converted to RAS+
(shared/DESIGN.md §6); shear is refused.  A fourth, non-spatial axis (``kinds`` other than
``domain``/``space``, or a ``none`` space direction) is the time axis; it may
be the first or the last axis.

Encodings: ``raw`` data are memory-mapped through the header's data offset
(``line skip`` and ``byte skip`` included), attached or in a detached data
file; ``gzip`` and ``bzip2`` data are decompressed once, fully, on the first
read (refused when larger than physical memory); ``ascii`` is parsed likewise.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from ..errors import DataError
from ..model.orientation import SPACES_TO_RAS
from ._common import (MappedSource, check_deflate_size, check_dims, check_file_size, data_nbytes,
                      guard_memory, inflate, need, require_file, to_native)

#: NRRD type names -> numpy type codes (the NRRD 5 spec's list)
NRRD_TYPES = {
    **dict.fromkeys(("signed char", "int8", "int8_t"), "i1"),
    **dict.fromkeys(("uchar", "unsigned char", "uint8", "uint8_t"), "u1"),
    **dict.fromkeys(("short", "short int", "signed short", "signed short int", "int16",
                     "int16_t"), "i2"),
    **dict.fromkeys(("ushort", "unsigned short", "unsigned short int", "uint16", "uint16_t"), "u2"),
    **dict.fromkeys(("int", "signed int", "int32", "int32_t"), "i4"),
    **dict.fromkeys(("uint", "unsigned int", "uint32", "uint32_t"), "u4"),
    **dict.fromkeys(("longlong", "long long", "long long int", "signed long long",
                     "signed long long int", "int64", "int64_t"), "i8"),
    **dict.fromkeys(("ulonglong", "unsigned long long", "unsigned long long int", "uint64",
                     "uint64_t"), "u8"),
    "float": "f4", "double": "f8",
}

ENCODINGS = {"raw": "raw", "gzip": "gzip", "gz": "gzip", "bzip2": "bzip2", "bz2": "bzip2",
             "ascii": "ascii", "text": "ascii", "txt": "ascii"}

SPATIAL_KINDS = ("domain", "space")


def _time_axis(path: str, header: dict, ndim: int) -> int | None:
    """Index (NRRD order, fastest first) of the non-spatial axis of a 4D file."""
    if ndim == 3:
        return None
    kinds = header.get("kinds")
    if kinds is not None and len(kinds) == ndim:
        other = [i for i, k in enumerate(kinds) if str(k).lower() not in SPATIAL_KINDS]
        if len(other) == 1:
            axis = other[0]
        elif not other:
            axis = None
        else:
            raise DataError(f"{path}: 4D NRRD with several non-spatial axes (kinds {kinds})")
    else:
        axis = None
    if axis is None:
        dirs = header.get("space directions")
        if dirs is not None:
            none_rows = [i for i, row in enumerate(np.asarray(dirs, dtype=float))
                         if not np.all(np.isfinite(row))]
            axis = none_rows[0] if len(none_rows) == 1 else ndim - 1
        else:
            axis = ndim - 1
    if axis not in (0, ndim - 1):
        raise DataError(f"{path}: the non-spatial axis of a 4D NRRD must be the first or the "
                        f"last axis, found it at position {axis}")
    return axis


def _geometry(path: str, header: dict, spatial: list[int]) -> tuple[list, list, Any]:
    """``(spacing, origin, axes)`` of the spatial axes from the header."""
    origin = header.get("space origin")
    origin = [0.0, 0.0, 0.0] if origin is None else [float(v) for v in np.asarray(origin)]
    dirs = header.get("space directions")
    if dirs is not None:
        m = np.asarray(dirs, dtype=float)
        if m.ndim != 2 or m.shape[1] != 3 or len(origin) != 3:
            raise DataError(f"{path}: NRRD space dimension must be 3, got space directions "
                            f"{dirs!r}")
        axes = m[spatial].T  # columns: world direction of x, y, z index steps
        if not np.all(np.isfinite(axes)) or not np.all(np.isfinite(origin)):
            raise DataError(f"{path}: a spatial axis has no space direction: {dirs!r}")
        space = str(header.get("space", "")).lower()
        if space in SPACES_TO_RAS:
            flip = np.asarray(SPACES_TO_RAS[space], np.float64)
            axes, origin = axes * flip[:, None], list(np.multiply(origin, flip))
        return list(np.linalg.norm(axes, axis=0)), origin, axes
    sp = header.get("spacings")
    spacing = [1.0, 1.0, 1.0]
    if sp is not None:
        spacing = [float(sp[i]) if np.isfinite(sp[i]) else 1.0 for i in spatial]
    if len(origin) != 3:
        raise DataError(f"{path}: NRRD space origin must have 3 values, got {origin!r}")
    return spacing, origin, None


def _skip_lines(path: str, offset: int, lines: int) -> int:
    """Offset after ``lines`` newline-terminated lines starting at ``offset``."""
    with open(path, "rb") as f:
        f.seek(offset)
        for _ in range(lines):
            f.readline()
        return f.tell()


class NrrdSource(MappedSource):
    """An NRRD volume: memory-mapped when raw-encoded, decompressed once otherwise.

    Parameters
    ----------
    path : str
        ``.nrrd`` (attached data) or ``.nhdr`` (detached header).
    spacing, origin : (x, y, z), optional
        Override the header.

    Raises
    ------
    DataFileNotFound
        The header or the detached data file does not exist.
    DataError
        Unparsable header, unsupported type or encoding, bad sizes, or data
        that are shorter or longer than the header says.
    """

    format = "nrrd"

    def __init__(self, path: str, *, spacing: Any = None, origin: Any = None) -> None:
        pynrrd = need("nrrd", "NRRD")
        path = os.fspath(path)
        require_file(path)
        try:
            with open(path, "rb") as f:
                header = pynrrd.read_header(f)
                header_end = f.tell()
        except (pynrrd.NRRDError, ValueError, StopIteration, UnicodeError, IndexError) as exc:
            raise DataError(f"{path}: not a readable NRRD header: {exc or type(exc).__name__}") \
                from None
        for field in ("type", "dimension", "sizes", "encoding"):
            if field not in header:
                raise DataError(f"{path}: NRRD header has no '{field}' field")
        code = NRRD_TYPES.get(str(header["type"]).lower())
        if code is None:
            raise DataError(f"{path}: unsupported dtype {header['type']!r} (NRRD types: "
                            "int8 .. uint64, float, double)")
        dt = np.dtype(code)
        if dt.itemsize > 1:
            endian = str(header.get("endian", "")).lower()
            if endian not in ("little", "big"):
                raise DataError(f"{path}: NRRD header needs 'endian: little' or 'endian: big' "
                                f"for type {header['type']!r}")
            dt = dt.newbyteorder("<" if endian == "little" else ">")
        sizes = [int(s) for s in np.asarray(header["sizes"]).ravel()]
        if len(sizes) != int(header["dimension"]):
            raise DataError(f"{path}: NRRD 'sizes' has {len(sizes)} entries but 'dimension' is "
                            f"{header['dimension']}")
        if len(sizes) not in (3, 4):
            raise DataError(f"{path}: wrong number of dims: expected a 3D or 4D NRRD, got "
                            f"dimension {len(sizes)} (sizes {sizes})")
        t_axis = _time_axis(path, header, len(sizes))
        spatial = [i for i in range(len(sizes)) if i != t_axis]
        dims, _ = check_dims(path, [sizes[i] for i in spatial] +
                             ([] if t_axis is None else [sizes[t_axis]]), "sizes")
        n_steps = 1 if t_axis is None else sizes[t_axis]
        nbytes = data_nbytes(dims, n_steps, dt)

        encoding = ENCODINGS.get(str(header["encoding"]).lower())
        if encoding is None:
            raise DataError(f"{path}: unsupported NRRD encoding {header['encoding']!r} "
                            f"(supported: {', '.join(sorted(set(ENCODINGS)))})")
        data_file = header.get("data file", header.get("datafile"))
        if data_file is not None:
            data_file = str(data_file)
            if data_file.upper().startswith("LIST") or len(data_file.split()) > 1:
                raise DataError(f"{path}: NRRD data split over several files ({data_file!r}) "
                                "is not supported")
            data_path = os.path.join(os.path.dirname(path), data_file)
            require_file(data_path, f"data file named by {path}")
            start = 0
        else:
            data_path, start = path, header_end
        start = _skip_lines(data_path, start, int(header.get("line skip", header.get("lineskip", 0))))
        byte_skip = int(header.get("byte skip", header.get("byteskip", 0)))
        if byte_skip < -1:
            raise DataError(f"{path}: NRRD byte skip must be -1 or more, got {byte_skip}")

        spacing_h, origin_h, axes = _geometry(path, header, spatial)
        super().__init__(path, dims, dt, spacing_h, origin_h, n_steps, spacing_override=spacing,
                         origin_override=origin, axes=axes,
                         info={"encoding": encoding, "data_file": data_path})
        self._encoding, self._data_path, self._start = encoding, data_path, start
        self._file_dtype, self._byte_skip = dt, byte_skip
        # file order (fastest first) reversed is C order; time moves to the front
        c_shape = tuple(sizes[::-1])
        c_time = None if t_axis is None else len(sizes) - 1 - t_axis
        self._c_shape, self._c_time = c_shape, c_time

        size = os.path.getsize(data_path)
        if encoding == "raw":
            what = f"sizes {sizes} x {dt.name}"
            if byte_skip == -1:  # the data are the last bytes of the file
                offset = size - nbytes
                if offset < start:
                    check_file_size(data_path, size, start + nbytes,
                                    f"data start at byte {start} + {what}")
            else:
                offset = start + byte_skip
                check_file_size(data_path, size, offset + nbytes,
                                f"data start at byte {offset} + {what}")
            self._set_map(data_path, dt, offset, c_shape, c_time or 0)
        else:
            if encoding == "gzip":
                check_deflate_size(data_path, nbytes, size - start)
            if byte_skip == -1 and encoding != "ascii":
                raise DataError(f"{path}: byte skip -1 with {encoding} encoding is not supported")
            guard_memory(path, nbytes + max(byte_skip, 0),
                         f"decompressing the {encoding}-encoded data")

    def _whole(self) -> np.ndarray:
        """Decompressed (or parsed) data as ``[t, z, y, x]``, kept after the first read."""
        arr = self._cache.get("data")
        if arr is None:
            dt, skip = self._file_dtype, max(self._byte_skip, 0)
            count = int(np.prod(self._c_shape, dtype=object))
            if self._encoding == "ascii":
                with open(self._data_path, "rb") as f:
                    f.seek(self._start)
                    words = f.read().split()
                if len(words) != count:
                    raise DataError(f"{self._data_path}: file size does not match the header: "
                                    f"the ascii data hold {len(words)} values but the sizes "
                                    f"need {count}")
                flat = np.array(words, dtype=np.float64 if dt.kind == "f" else np.int64).astype(dt)
            else:
                buf = inflate(self._data_path, self._start, self._encoding,
                              skip + count * dt.itemsize)
                flat = np.frombuffer(buf, dtype=dt, offset=skip)
            arr = to_native(flat.reshape(self._c_shape))
            arr = arr[np.newaxis] if self._c_time is None else np.moveaxis(arr, self._c_time, 0)
            arr.flags.writeable = False
            self._cache["data"] = arr
        return arr

    def _read(self, box, t):
        if self._encoding == "raw":
            return super()._read(box, t)
        (x0, x1), (y0, y1), (z0, z1) = box
        return self._whole()[t, z0:z1, y0:y1, x0:x1]

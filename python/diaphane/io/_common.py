"""Helpers shared by the readers: header checks, size guards, sidecars, NaN counts.

Every reader validates its header with these functions *before* it maps or
allocates anything, so that a header claiming 100000³ voxels for a 1 KB file
fails at once with a message instead of trying to allocate.  Every message
starts with the path of the offending file (shared/DESIGN.md §2, "Data sources").

Two base classes carry the behaviour common to all readers:

- :class:`ReaderSource` applies the ``spacing=`` / ``origin=`` overrides,
  turns the header's axes into the volume's orientation, refuses reads
  that would not fit in the machine's physical memory, and warns about NaN
  voxels when a whole time step is opened as a :class:`~diaphane.volume.Volume`.
- :class:`MappedSource` serves formats whose voxels lie uncompressed in one
  file: it memory-maps them, so that :meth:`~diaphane.io.base.Source.read`
  returns views of the map and a rank's memory is about its brick.
"""

from __future__ import annotations

import bz2
import json
import math
import os
import sys
import warnings
import zlib
from typing import Any, Iterable, Sequence

import numpy as np

from .._optional import require
from ..model.orientation import from_axes
from ..errors import DataWarning, DataError, DataFileNotFound
from .base import Box, Source, check_box

#: largest size along one axis (voxel indices must fit a signed 32-bit integer)
MAX_DIM = 2**31 - 1

#: deflate (gzip, zlib) never compresses better than about 1032:1
MAX_DEFLATE_RATIO = 1100

#: bytes per chunk of the NaN count and of decompression
CHUNK_BYTES = 16 * 2**20

SUPPORTED_DTYPES = ("uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64",
                    "float16", "float32", "float64")


_PACKAGE_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def warn(message: str) -> None:
    """Issue a :class:`DataWarning`, attributed to the first caller outside diaphane."""
    frame, level = sys._getframe(0), 1
    while frame is not None and frame.f_code.co_filename.startswith(_PACKAGE_DIR):
        frame, level = frame.f_back, level + 1
    warnings.warn(message, DataWarning, stacklevel=level)


# -- optional packages ---------------------------------------------------

def need(module: str, fmt: str) -> Any:
    """Import an optional package, or raise MissingDependency naming the extra that brings it."""
    return require(module, f"reading {fmt} files")


# -- files -----------------------------------------------------------------

def require_file(path: str, what: str = "file") -> str:
    """Raise :class:`DataFileNotFound` unless ``path`` is an existing file."""
    if not os.path.exists(path):
        raise DataFileNotFound(f"{path}: {what} does not exist")
    if os.path.isdir(path):
        raise DataError(f"{path}: expected a {what}, found a folder")
    return path


def require_dir(path: str, what: str = "folder") -> str:
    """Raise :class:`DataFileNotFound` unless ``path`` is an existing folder."""
    if not os.path.exists(path):
        raise DataFileNotFound(f"{path}: {what} does not exist")
    if not os.path.isdir(path):
        raise DataError(f"{path}: expected a {what}, found a file")
    return path


def sidecar_path(path: str) -> str:
    """``NAME.json`` beside ``NAME.ext`` (``NAME.raw`` -> ``NAME.json``)."""
    return os.path.splitext(path)[0] + ".json"


def read_sidecar(path: str, keys: Iterable[str]) -> dict[str, Any]:
    """Read a JSON sidecar holding an object; unknown keys are reported and dropped."""
    try:
        with open(path, encoding="utf-8") as f:
            meta = json.load(f)
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: sidecar is not valid JSON: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: sidecar is not UTF-8 text") from exc
    if not isinstance(meta, dict):
        raise DataError(f"{path}: sidecar must hold a JSON object, got {type(meta).__name__}")
    keys = tuple(keys)
    unknown = sorted(k for k in meta if k not in keys)
    if unknown:
        warn(f"{path}: ignoring unknown sidecar keys {unknown} (known: {list(keys)})")
    return {k: v for k, v in meta.items() if k in keys}


def is_gzip(path: str) -> bool:
    """Whether the file starts with the gzip magic bytes."""
    with open(path, "rb") as f:
        return f.read(2) == b"\x1f\x8b"


# -- dtypes, dims, sizes -----------------------------------------------------

def parse_dtype(path: str, value: Any, byte_order: str | None = None) -> np.dtype:
    """A numpy dtype from a name such as ``"uint16"``, ``"<f4"`` or a dtype object.

    Parameters
    ----------
    path : str
        File the dtype belongs to (for messages).
    value : str or numpy.dtype
        The dtype as declared.
    byte_order : {"little", "big", "native", "<", ">", "="}, optional
        Byte order of the data in the file; overrides an order in ``value``.

    Raises
    ------
    DataError
        Unknown names (typos, ``"uint128"``) and unsupported kinds (complex,
        bool, strings, structured records).
    """
    if value is None:
        raise DataError(f"{path}: no dtype given (one of {', '.join(SUPPORTED_DTYPES)})")
    try:
        dt = np.dtype(value)
    except (TypeError, ValueError):
        raise DataError(f"{path}: unsupported dtype {value!r} (supported: "
                        f"{', '.join(SUPPORTED_DTYPES)})") from None
    dt = check_dtype(path, dt, value)
    if byte_order is not None:
        order = {"little": "<", "big": ">", "native": "=", "<": "<", ">": ">", "=": "="}.get(
            str(byte_order).lower())
        if order is None:
            raise DataError(f"{path}: byte_order must be 'little' or 'big', got {byte_order!r}")
        dt = dt.newbyteorder(order)
    return dt


def check_dtype(path: str, dt: np.dtype, declared: Any = None) -> np.dtype:
    """Raise :class:`DataError` unless ``dt`` is a plain integer or float type."""
    if dt.kind not in "uif" or dt.itemsize > 8 or dt.fields is not None or dt.shape:
        shown = declared if declared is not None else str(dt)
        raise DataError(f"{path}: unsupported dtype {shown!r} (supported: "
                        f"{', '.join(SUPPORTED_DTYPES)})")
    return dt


def check_dims(path: str, dims: Any, what: str = "dims") -> tuple[tuple[int, int, int], int]:
    """Validate ``[x, y, z]`` or ``[x, y, z, t]`` sizes before anything is allocated.

    Returns
    -------
    dims : (nx, ny, nz)
    n_steps : int
        The fourth entry, or 1.

    Raises
    ------
    DataError
        Wrong number of entries, entries that are not integers, zero or
        negative sizes, sizes beyond :data:`MAX_DIM`.
    """
    try:
        vals = list(dims)
    except TypeError:
        raise DataError(f"{path}: {what} must be a list [x, y, z] or [x, y, z, t], "
                        f"got {dims!r}") from None
    if len(vals) not in (3, 4):
        raise DataError(f"{path}: wrong number of dims: expected 3 (x, y, z) or 4 (x, y, z, t), "
                        f"got {len(vals)}: {list(vals)}")
    out = []
    for v in vals:
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer, float, np.floating)) \
                or v != v or (isinstance(v, (float, np.floating)) and not float(v).is_integer()):
            raise DataError(f"{path}: {what} must be integers, got {list(vals)}")
        out.append(int(v))
    names = "(x, y, z, t)" if len(out) == 4 else "(x, y, z)"
    shown = f"{what} {names} = ({', '.join(map(str, out))})"
    if min(out) < 1:
        raise DataError(f"{path}: {shown}: every size must be at least 1 (zero or negative dims)")
    if max(out) > MAX_DIM:
        raise DataError(f"{path}: {shown}: absurd dims, a size exceeds {MAX_DIM}")
    return (out[0], out[1], out[2]), (out[3] if len(out) == 4 else 1)


def dims_from_shape(path: str, shape: Sequence[int]) -> tuple[tuple[int, int, int], int]:
    """``(dims, n_steps)`` of an array shaped ``[z, y, x]`` or ``[t, z, y, x]``."""
    shape = tuple(int(s) for s in shape)
    if len(shape) not in (3, 4):
        raise DataError(f"{path}: wrong number of dims: expected a 3D array [z, y, x] or a 4D "
                        f"array [t, z, y, x], got shape {shape}")
    return check_dims(path, shape[::-1], "dims")


def data_nbytes(dims: Sequence[int], n_steps: int, dtype: np.dtype) -> int:
    """Bytes of all time steps (Python integers: no overflow)."""
    nx, ny, nz = (int(d) for d in dims)
    return nx * ny * nz * int(n_steps) * np.dtype(dtype).itemsize


def box_nbytes(box: Box, dtype: np.dtype) -> int:
    (x0, x1), (y0, y1), (z0, z1) = box
    return (x1 - x0) * (y1 - y0) * (z1 - z0) * np.dtype(dtype).itemsize


def check_file_size(path: str, actual: int, expected: int, what: str,
                    noun: str = "the file") -> None:
    """Raise :class:`DataError` when a file is shorter or longer than its header says.

    Parameters
    ----------
    path : str
    actual : int
        Bytes in the file.
    expected : int
        Bytes the header declares (data offset included).
    what : str
        How ``expected`` was computed, e.g. ``"offset 0 + dims (4, 5, 6) x uint16"``.
    noun : str
        What ``actual`` measures, for the message.
    """
    if actual == expected:
        return
    kind = "too short" if actual < expected else "too long"
    raise DataError(f"{path}: file size does not match the header ({kind}): {noun} has "
                    f"{actual} bytes but {what} needs {expected} bytes")


def check_deflate_size(path: str, declared: int, compressed: int) -> None:
    """Refuse at once a gzip file that cannot possibly hold the declared data."""
    if declared > MAX_DEFLATE_RATIO * compressed + 4096:
        raise DataError(f"{path}: file size does not match the header: the header declares "
                        f"{declared} bytes of data but the file has only {compressed} compressed "
                        f"bytes, and gzip cannot compress more than about 1000:1 (absurd dims or "
                        "a truncated file)")


def physical_memory() -> int | None:
    """Bytes of physical memory of this machine, or None when unknown."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


def _fmt_bytes(n: int) -> str:
    for unit, size in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            return f"{n} bytes ({n / size:.1f} {unit})"
    return f"{n} bytes"


def guard_memory(path: str, nbytes: int, what: str) -> None:
    """Raise :class:`DataError` when ``nbytes`` exceed the machine's physical memory."""
    mem = physical_memory()
    if mem is not None and nbytes > mem:
        raise DataError(f"{path}: {what} needs {_fmt_bytes(nbytes)}, more than the "
                        f"{_fmt_bytes(mem)} of physical memory of this machine")


def as_triple(path: str, name: str, value: Any, positive: bool) -> tuple[float, float, float]:
    """Three finite floats (x, y, z) from a sequence or a single number."""
    try:
        vals = tuple(float(v) for v in value)
    except TypeError:
        try:
            vals = (float(value),) * 3
        except (TypeError, ValueError):
            raise DataError(f"{path}: {name} must be three numbers (x, y, z), "
                            f"got {value!r}") from None
    except ValueError:
        raise DataError(f"{path}: {name} must be three numbers (x, y, z), got {value!r}") from None
    if len(vals) != 3:
        raise DataError(f"{path}: {name} must be three numbers (x, y, z), got {len(vals)}: "
                        f"{value!r}")
    if not all(math.isfinite(v) for v in vals) or (positive and min(vals) <= 0):
        need_ = "positive and finite" if positive else "finite"
        raise DataError(f"{path}: {name} must be {need_}, got {value!r}")
    return vals  # type: ignore[return-value]


# -- arrays ------------------------------------------------------------------

def to_native(array: np.ndarray) -> np.ndarray:
    """``array`` in native byte order; a view (no copy) when it already is."""
    if array.dtype.isnative:
        return array
    return array.astype(array.dtype.newbyteorder("="))


def count_nan(array: np.ndarray) -> int:
    """Number of NaN voxels, in chunks along the first axis (cheap on memory maps)."""
    if array.dtype.kind != "f" or array.size == 0:
        return 0
    step = max(1, CHUNK_BYTES // max(1, array[0].nbytes))
    return int(sum(np.count_nonzero(np.isnan(array[i:i + step]))
                   for i in range(0, array.shape[0], step)))


def inflate(path: str, offset: int, encoding: str, nbytes: int) -> bytearray:
    """Decompress a gzip/zlib or bzip2 stream starting at ``offset`` into exactly ``nbytes``.

    Never produces more than ``nbytes + 1`` bytes (a decompression bomb stops
    early); multi-member gzip streams are followed.

    Raises
    ------
    DataError
        The stream is corrupt, or holds fewer or more than ``nbytes`` bytes.
    """
    bz = encoding == "bzip2"

    def new():
        return bz2.BZ2Decompressor() if bz else zlib.decompressobj(zlib.MAX_WBITS | 32)

    out, dec, data, limit = bytearray(), new(), b"", nbytes + 1
    try:
        with open(path, "rb") as f:
            f.seek(offset)
            while len(out) < limit:
                if dec.eof:  # another gzip member, or padding after the stream
                    data = dec.unused_data + data or f.read(CHUNK_BYTES)
                    if not data:
                        break
                    if not data.strip(b"\0"):
                        data = b""
                        continue
                    dec = new()
                if not data and (not bz or dec.needs_input):
                    data = f.read(CHUNK_BYTES)
                    if not data:
                        break
                out += dec.decompress(data, limit - len(out))
                data = b"" if bz else dec.unconsumed_tail
    except (zlib.error, OSError, EOFError, ValueError) as exc:
        raise DataError(f"{path}: compressed data is corrupt ({encoding}): {exc}") from None
    if len(out) != nbytes:
        kind, got = ("too short", str(len(out))) if len(out) < nbytes else \
            ("too long", f"more than {nbytes}")
        raise DataError(f"{path}: file size does not match the header ({kind}): the data "
                        f"decompress to {got} bytes but the header needs {nbytes} bytes")
    return out


# -- containers (HDF5, Zarr) -------------------------------------------------

def split_inner_path(path: str, extensions: Sequence[str]) -> tuple[str, str | None]:
    """Split ``"file.h5:/group/data"`` into ``("file.h5", "/group/data")``.

    Only when ``path`` itself does not exist and the part before the colon ends
    with one of ``extensions``; otherwise ``(path, None)``.
    """
    if os.path.exists(path) or ":" not in path:
        return path, None
    lower = path.lower()
    for ext in extensions:
        i = lower.find(ext + ":")
        if i >= 0:
            return path[:i + len(ext)], path[i + len(ext) + 1:] or None
    return path, None


def pick_array(path: str, arrays: dict[str, tuple[int, ...]], what: str, option: str) -> str:
    """The only 3D/4D array of a container, or a :class:`DataError` listing the candidates.

    Parameters
    ----------
    arrays : dict
        Every array in the container: name -> shape.
    what : str
        ``"dataset"`` or ``"array"``.
    option : str
        The option that chooses one, named in the message.
    """
    volumes = sorted(name for name, shape in arrays.items() if len(shape) in (3, 4))
    if len(volumes) == 1:
        return volumes[0]
    listing = ", ".join(f"{n} {tuple(arrays[n])}" for n in (volumes or sorted(arrays))) or "none"
    if not volumes:
        raise DataError(f"{path}: wrong number of dims: no 3D or 4D {what} in the file "
                        f"({what}s found: {listing})")
    raise DataError(f"{path}: {len(volumes)} 3D/4D {what}s, choose one with {option}=: {listing}")


def geometry_from_attrs(path: str, attrs: Any) -> tuple[Any, Any]:
    """``(spacing, origin)`` from array attributes, None where absent.

    ``spacing`` and ``origin`` are read in (x, y, z) order, the project's
    convention; ``element_size_um`` (Fiji/ilastik) is in the array's axis order
    ``(z, y, x)`` and is reversed.
    """
    def get(key):
        v = attrs.get(key) if hasattr(attrs, "get") else None
        if v is None:
            return None
        v = np.asarray(v, dtype=np.float64).ravel()
        if v.size != 3:
            raise DataError(f"{path}: attribute {key!r} must hold 3 numbers, got {v.tolist()}")
        return v.tolist()

    spacing = get("spacing")
    if spacing is None and (um := get("element_size_um")) is not None:
        spacing = um[::-1]
    return spacing, get("origin")


# -- base classes ------------------------------------------------------------

class ReaderSource(Source):
    """A :class:`~diaphane.io.base.Source` with the checks every reader shares.

    Parameters
    ----------
    path : str
        The file or folder read.
    dims : (nx, ny, nz)
    dtype : numpy.dtype
        The dtype :meth:`read` returns (native byte order).
    spacing, origin : (x, y, z)
        As found in the header.
    n_steps : int
        Number of time steps.
    spacing_override, origin_override : (x, y, z), optional
        The ``spacing=`` / ``origin=`` options; they replace the header's values.
    axes : 3x3 array, optional
        World steps of the i, j, k index axes (columns), from the header, in
        RAS+: the volume's ``direction`` is their normalised columns (a
        rotation or reflection; shear is refused with a :class:`DataError`).
    modality : str, optional
        ``"CT"``, ``"MR"``, ... when the header says.
    info : dict, optional
        Format-specific facts shown by ``diaphane info`` (dataset path, series, ...).
    """

    #: whether reads return views of a memory map (then no memory guard applies)
    memory_mapped: bool = False

    def __init__(self, path: str, dims: Sequence[int], dtype: np.dtype,
                 spacing: Any = (1.0, 1.0, 1.0), origin: Any = (0.0, 0.0, 0.0),
                 n_steps: int = 1, *, spacing_override: Any = None, origin_override: Any = None,
                 axes: Any = None, info: dict[str, Any] | None = None, modality: str | None = None) -> None:
        sp = as_triple(path, "spacing", spacing if spacing_override is None else spacing_override,
                       positive=True)
        org = as_triple(path, "origin", origin if origin_override is None else origin_override,
                        positive=False)
        super().__init__(path, dims, np.dtype(dtype).newbyteorder("="), sp, org, n_steps)
        self.info: dict[str, Any] = dict(info or {})
        self._cache: dict[str, Any] = {}
        self._nan_counts: dict[int, int] = {}
        if axes is not None:
            _, self.direction = from_axes(path, axes)
        self.modality = modality

    def read(self, box: Sequence[Sequence[int]] | None = None, t: int = 0) -> np.ndarray:
        """Read a sub-box of time step ``t`` as an array indexed ``[z, y, x]``.

        Raises :class:`DataError` instead of allocating a box larger than the
        machine's physical memory.  See :meth:`diaphane.io.base.Source.read`.
        """
        b = check_box(box, self.dims, self.path)
        if not self.memory_mapped:
            guard_memory(self.path, box_nbytes(b, self.dtype),
                         f"reading box {b} of {self.dtype}")
        return super().read(b, t)

    def nan_count(self, t: int = 0) -> int:
        """Number of NaN voxels of time step ``t`` (one chunked pass, then cached)."""
        if t not in self._nan_counts:
            self._nan_counts[t] = count_nan(self.read(None, t)) if self.dtype.kind == "f" else 0
        return self._nan_counts[t]

    def volume(self, t: int = 0):
        """The whole time step ``t`` as a :class:`~diaphane.volume.Volume`.

        Warns (:class:`DataWarning`) with the count of NaN voxels, which are
        rendered transparent.  The array is a memory map where the format
        allows.
        """
        vol = super().volume(t)
        if vol.dtype.kind == "f" and t not in self._nan_counts:
            self._nan_counts[t] = count_nan(vol.array)
        n = self._nan_counts.get(t, 0)
        if n:
            step = f" of time step {t}" if self.n_steps > 1 else ""
            total = vol.array.size
            warn(f"{self.path}: {n} of {total} voxels{step} are NaN; they are rendered "
                 "transparent")
            try:
                vol._nan_warned = True  # render() does not say it again
            except AttributeError:
                pass
        return vol

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_cache"] = {}  # memory maps and open handles are reopened where unpickled
        return state


class MappedSource(ReaderSource):
    """A reader whose voxels lie uncompressed in one file, read through ``np.memmap``.

    Subclasses call :meth:`_set_map` from their constructor.  Reads return views
    of the map (no copy) when the file's byte order is native; otherwise only
    the box read is converted.
    """

    def _set_map(self, data_path: str, file_dtype: np.dtype, offset: int,
                 shape: Sequence[int], time_axis: int = 0, order: str = "C") -> None:
        """Describe the map: ``shape`` in the file's C order; ``time_axis`` is the
        axis of time steps (moved to the front); a 3D shape has no time axis."""
        self._map_args = (data_path, np.dtype(file_dtype), int(offset), tuple(shape),
                          int(time_axis), order)
        self.memory_mapped = np.dtype(file_dtype).isnative
        self.info.setdefault("file_dtype", str(np.dtype(file_dtype)))

    def _mapped(self) -> np.ndarray:
        """The memory map as ``[t, z, y, x]`` (opened on first use, per process)."""
        mm = self._cache.get("map")
        if mm is None:
            data_path, dt, offset, shape, time_axis, order = self._map_args
            mm = np.memmap(data_path, dtype=dt, mode="r", offset=offset, shape=shape, order=order)
            mm = mm[np.newaxis] if len(shape) == 3 else np.moveaxis(mm, time_axis, 0)
            self._cache["map"] = mm
        return mm

    def _read(self, box: Box, t: int) -> np.ndarray:
        (x0, x1), (y0, y1), (z0, z1) = box
        return to_native(self._mapped()[t, z0:z1, y0:y1, x0:x1])

    def read_brick(self, box: Sequence[Sequence[int]] | None = None, t: int = 0) -> np.ndarray:
        """Read a sub-box with plain file reads, one z-plane's row block at a time,
        instead of through the map: pages of the file outside the box (a brick
        split along x shares every page with its neighbours) never enter this
        process's memory."""
        args = getattr(self, "_map_args", None)
        if args is None:  # not mapped (compressed data): reads go through the reader
            return super().read_brick(box, t)
        data_path, dt, offset, shape, time_axis, order = args
        if order != "C" or not (len(shape) == 3 or time_axis == 0):
            return super().read_brick(box, t)
        b = check_box(box, self.dims, self.path)
        if not 0 <= int(t) < self.n_steps:
            raise DataError(f"{self.path}: time step {t} out of range (0..{self.n_steps - 1})")
        (x0, x1), (y0, y1), (z0, z1) = b
        nx, ny, nz = self.dims
        item = dt.itemsize
        out = np.empty((z1 - z0, y1 - y0, x1 - x0), dt.newbyteorder("="))
        block = np.empty((y1 - y0, nx), dt)
        raw = block.view(np.uint8).reshape(-1)
        with open(data_path, "rb", buffering=0) as fh:
            for k in range(z0, z1):
                pos = offset + ((int(t) * nz + k) * ny + y0) * nx * item
                got = os.preadv(fh.fileno(), [raw], pos) if hasattr(os, "preadv") else None
                if got is None:
                    fh.seek(pos)
                    got = fh.readinto(raw)
                if got != raw.nbytes:
                    raise DataError(f"{self.path}: short read at byte {pos} ({got} of {raw.nbytes})")
                out[k - z0] = block[:, x0:x1]
        return out

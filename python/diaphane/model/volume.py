"""The ``Volume``: a numpy array on a regular grid in world space.

Conventions (shared/DESIGN.md §2): the array is indexed ``[z, y, x]`` (C order,
x fastest), ``dims = (nx, ny, nz)``, voxel ``(i, j, k)`` sits at
``origin + (i, j, k) * spacing`` and the domain is the closed box from the first
to the last voxel centre.  The array is never copied unless its dtype or byte
order has to change, in which case a warning says so.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from ..errors import DataError
from . import orientation

#: dtypes the renderer samples natively, without conversion
NATIVE_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16), np.dtype(np.int16), np.dtype(np.float32))


def _triple(value: Any, name: str, positive: bool) -> tuple[float, float, float]:
    try:
        vals = tuple(float(v) for v in value)
    except TypeError:
        vals = (float(value),) * 3
    except ValueError as exc:
        raise DataError(f"{name} must be three numbers, got {value!r}") from exc
    if len(vals) != 3:
        raise DataError(f"{name} must be three numbers (x, y, z), got {len(vals)}: {value!r}")
    for v in vals:
        if not math.isfinite(v):
            raise DataError(f"{name} must be finite, got {value!r}")
        if positive and v <= 0:
            raise DataError(f"{name} must be positive, got {value!r}")
    return vals  # type: ignore[return-value]


def as_native_array(array: Any, what: str = "volume") -> np.ndarray:
    """Return ``array`` as a 3D numpy array of a native dtype, copying only if needed."""
    if not isinstance(array, np.ndarray):
        array = np.asarray(array)
    if array.ndim != 3:
        raise DataError(f"{what}: expected a 3D array indexed [z, y, x], got shape {array.shape}")
    dt = array.dtype
    if dt.kind not in "uif" or dt.itemsize > 8:
        raise DataError(
            f"{what}: unsupported dtype {dt} (use uint8, uint16, int16 or float32; "
            "other integer and float types are converted)")
    if not dt.isnative:
        warnings.warn(f"{what}: converting non-native byte order {dt} to native (copies the array)",
                      stacklevel=3)
        array = array.astype(dt.newbyteorder("="))
        dt = array.dtype
    if dt in NATIVE_DTYPES:
        return array
    if dt == np.int8:
        warnings.warn(f"{what}: converting int8 to int16 (copies the array)", stacklevel=3)
        return array.astype(np.int16)
    if dt.kind == "f":
        warnings.warn(f"{what}: converting {dt} to float32 (copies the array; precision is reduced)",
                      stacklevel=3)
        return array.astype(np.float32)
    # wider integers: exact in float32 only up to 2**24
    warnings.warn(f"{what}: converting {dt} to float32 (copies the array; integers beyond 2**24 "
                  "lose precision)", stacklevel=3)
    return array.astype(np.float32)


@dataclass(frozen=True)
class Domain:
    """Where a volume lives, without its voxels: the grid (``dims``, ``spacing``,
    ``origin``), its world box, and the finite value range when it is known.

    It is what every rank knows of a volume that no rank holds whole (a brick of
    it, a series of it); ``Camera.fit`` and the default transfer function need
    nothing more.
    """

    dims: tuple[int, int, int]
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    value_range: tuple[float, float] | None = None
    name: str | None = None
    n_steps: int = 1
    #: orthonormal 3x3 (rows), columns the world directions of the index axes (DESIGN §6)
    direction: tuple | None = None
    #: voxel counts over ``value_range`` (the whole volume's, reduced across ranks), for
    #: the data-aware default transfer function
    histogram: tuple | None = None
    #: "CT", "MR", ... when the file says (or a heuristic found it)
    modality: str | None = None
    #: the world box of data without a grid (a mesh: ``dims`` are then zeros)
    box: tuple | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "direction", orientation.as_direction(self.direction, self.name or "domain"))
        if self.histogram is not None:
            object.__setattr__(self, "histogram", tuple(int(c) for c in self.histogram))
        object.__setattr__(self, "dims", tuple(int(n) for n in self.dims))
        object.__setattr__(self, "spacing", tuple(float(v) for v in self.spacing))
        object.__setattr__(self, "origin", tuple(float(v) for v in self.origin))
        if self.value_range is not None:
            object.__setattr__(self, "value_range", tuple(float(v) for v in self.value_range))

    @property
    def bounds(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """World-space box of the voxel centres: (low corner, high corner); for an
        oriented volume the axis-aligned box around its corners; for a mesh its box."""
        if self.box is not None:
            return self.box  # type: ignore[return-value]
        if orientation.is_identity(self.direction):
            hi = tuple(o + (n - 1) * s for o, n, s in zip(self.origin, self.dims, self.spacing))
            return self.origin, hi  # type: ignore[return-value]
        c = orientation.world_corners(self.dims, self.spacing, self.origin, self.direction)
        return tuple(map(float, c.min(axis=0))), tuple(map(float, c.max(axis=0)))  # type: ignore[return-value]

    @property
    def center(self) -> tuple[float, float, float]:
        lo, hi = self.bounds
        return tuple(0.5 * (a + b) for a, b in zip(lo, hi))  # type: ignore[return-value]

    @property
    def diagonal(self) -> float:
        """Length of the diagonal of the box of voxel centres (whatever its orientation)."""
        return math.hypot(*((n - 1) * s for n, s in zip(self.dims, self.spacing)))

    @property
    def index_to_world(self) -> np.ndarray:
        """4x4 matrix from homogeneous voxel indices (i, j, k, 1) to world points."""
        return orientation.index_to_world(self.spacing, self.origin, self.direction)

    def __repr__(self) -> str:
        label = f" {self.name!r}" if self.name else ""
        steps = f" steps={self.n_steps}" if self.n_steps != 1 else ""
        return f"<Domain{label} dims={self.dims} spacing={self.spacing}{steps}>"


class Volume:
    """A scalar field sampled on a regular grid.

    Parameters
    ----------
    array : numpy.ndarray
        3D array indexed ``[z, y, x]``; uint8, uint16, int16 and float32 are used
        as they are (no copy), other numeric types are converted with a warning.
    spacing : (sx, sy, sz)
        Distance between voxel centres along x, y, z in world units (e.g. mm).
    origin : (ox, oy, oz)
        World position of voxel ``(0, 0, 0)``.
    direction : 3x3, optional
        Orthonormal matrix (rotation or reflection) whose columns are the world
        directions of the x, y, z index axes (identity by default):
        ``world = origin + direction @ ((i, j, k) * spacing)``.  The array is
        used as it is; rays are carried into its index frame.  Shear is refused.
    opacity_unit : float, optional
        The length opacity is given per (default ``min(spacing)``); a coarse level
        of a pyramid keeps level 0's (DESIGN §6).

    Examples
    --------
    >>> import numpy as np, diaphane
    >>> vol = diaphane.Volume(np.zeros((4, 5, 6), np.uint8), spacing=(1, 1, 2))
    >>> vol.dims
    (6, 5, 4)
    """

    def __init__(self, array: Any, spacing: Sequence[float] = (1.0, 1.0, 1.0),
                 origin: Sequence[float] = (0.0, 0.0, 0.0), direction: Any = None, *, source: Any = None,
                 name: str | None = None, modality: str | None = None, opacity_unit: float | None = None) -> None:
        what = name or "volume"
        arr = as_native_array(array, what)
        nz, ny, nx = arr.shape
        if min(arr.shape) < 2:
            raise DataError(f"{what}: every axis needs at least 2 voxels, got dims (x, y, z) = "
                            f"({nx}, {ny}, {nz})")
        self._array = arr
        self._spacing = _triple(spacing, f"{what}: spacing", positive=True)
        self._origin = _triple(origin, f"{what}: origin", positive=False)
        self._direction = orientation.as_direction(direction, what)
        self.opacity_unit = opacity_unit_value(opacity_unit, what)
        self.source = source
        self.name = name
        #: "CT", "MR", ... (from the file, or given); None: unknown
        self.modality = modality if modality is not None else getattr(source, "modality", None)
        self._native = None
        self._value_range: tuple[float, float] | None = None
        self._nan_count: int | None = None

    # -- read-only views -------------------------------------------------
    @property
    def array(self) -> np.ndarray:
        return self._array

    @property
    def spacing(self) -> tuple[float, float, float]:
        return self._spacing

    @property
    def origin(self) -> tuple[float, float, float]:
        return self._origin

    @property
    def direction(self):
        """The orientation (rows of an orthonormal 3x3 matrix; identity by default)."""
        return self._direction

    @property
    def index_to_world(self) -> np.ndarray:
        """4x4 matrix from homogeneous voxel indices (i, j, k, 1) to world points."""
        return orientation.index_to_world(self._spacing, self._origin, self._direction)

    @property
    def dims(self) -> tuple[int, int, int]:
        nz, ny, nx = self._array.shape
        return (nx, ny, nz)

    @property
    def dtype(self) -> np.dtype:
        return self._array.dtype

    @property
    def domain(self) -> Domain:
        """The grid and the value range of this volume."""
        n_steps = getattr(self.source, "n_steps", 1) if self.source is not None else 1
        return Domain(self.dims, self._spacing, self._origin, self.value_range, self.name, n_steps,
                      self._direction, modality=self.modality)

    @property
    def bounds(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """World-space domain: (low corner, high corner) of the voxel centres."""
        return self._grid().bounds

    @property
    def center(self) -> tuple[float, float, float]:
        return self._grid().center

    @property
    def diagonal(self) -> float:
        return self._grid().diagonal

    def _grid(self) -> Domain:
        return Domain(self.dims, self._spacing, self._origin, direction=self._direction)

    def native(self):
        """The Rust-side handle (macrocell grid and statistics are cached on it)."""
        if self._native is None:
            from .. import _native
            self._native = _native.VolumeHandle(aligned(self._array, self), self._spacing, self._origin)
        return self._native

    def _stats(self) -> None:
        lo, hi, nans = self.native().value_range()
        self._value_range = (lo, hi)
        self._nan_count = nans

    @property
    def value_range(self) -> tuple[float, float]:
        """Finite (min, max) of the data, ignoring NaN; computed once, in parallel."""
        if self._value_range is None:
            self._stats()
        return self._value_range  # type: ignore[return-value]

    def histogram(self, bins: int = 512) -> np.ndarray:
        """Voxel counts in ``bins`` equal bins over :attr:`value_range` (finite
        values only; computed in parallel, cached per bin count)."""
        cache = self.__dict__.setdefault("_histograms", {})
        if bins not in cache:
            lo, hi = self.value_range
            if not (math.isfinite(lo) and math.isfinite(hi)):
                cache[bins] = np.zeros(bins, np.int64)
            else:
                cache[bins] = np.asarray(self.native().histogram(lo, hi if hi > lo else lo + 1.0, bins), np.int64)
        return cache[bins]

    @property
    def nan_count(self) -> int:
        if self._nan_count is None:
            self._stats()
        return self._nan_count  # type: ignore[return-value]

    def __repr__(self) -> str:
        nx, ny, nz = self.dims
        sx, sy, sz = self._spacing
        label = f" {self.name!r}" if self.name else ""
        return (f"<Volume{label} dims=({nx}, {ny}, {nz}) dtype={self.dtype} "
                f"spacing=({sx:g}, {sy:g}, {sz:g})>")


def aligned(array: np.ndarray, what: Any) -> np.ndarray:
    """``array`` as the renderer reads it: whole items at aligned addresses (a memory map
    at an odd file offset is copied, once, when it is first rendered)."""
    if array.flags.aligned:
        return array
    warnings.warn(f"{what}: the data are not aligned for {array.dtype} in memory (copies them to render)",
                  stacklevel=3)
    return np.array(array)
def opacity_unit_value(unit: Any, what: str) -> float | None:
    """A positive finite length, or None (opacity per ``min(spacing)``)."""
    if unit is None:
        return None
    try:
        u = float(unit)
    except (TypeError, ValueError):
        u = math.nan
    if not (math.isfinite(u) and u > 0):
        raise DataError(f"{what}: opacity_unit must be a positive length, got {unit!r}")
    return u


def ghost_layers(shading: bool) -> tuple[int, int]:
    """Ghost planes a brick needs beyond its owned box: (low side, high side).

    Trilinear samples need one plane on the high side; central-difference
    gradients one more below and two above (DESIGN §2).
    """
    return (1, 2) if shading else (0, 1)


def grow_box(owned, dims, shading: bool = True, preintegrate_step: float | None = None):
    """The stored box of ``owned``: grown by the ghost layers, clipped to ``dims``.

    Pre-integrating at lattice step ``preintegrate_step`` reads each segment's
    back sample up to a step beyond the owned box: ⌈step⌉ + 1 planes on both
    sides then (DESIGN §6), or the shading ghosts where those are more.
    """
    glo, ghi = ghost_layers(shading)
    if preintegrate_step is not None:
        g = math.ceil(preintegrate_step) + 1
        glo, ghi = max(glo, g), max(ghi, g)
    return tuple((max(0, lo - glo), min(n, hi + ghi)) for (lo, hi), n in zip(owned, dims))


class Brick:
    """A box of a larger volume: the planes it owns plus the ghost layers it stores.

    ``array`` holds the stored box (indexed ``[z, y, x]``); ``stored`` and
    ``owned`` are ``((x0, x1), (y0, y1), (z0, z1))`` index boxes of the whole
    domain of ``dims`` voxels.  A renderer given a brick takes exactly the
    samples whose position lies in the owned region (DESIGN §2), so the bricks
    of a split composite to the image of the whole.
    """

    def __init__(self, array: Any, stored, owned, dims: Sequence[int],
                 spacing: Sequence[float] = (1.0, 1.0, 1.0), origin: Sequence[float] = (0.0, 0.0, 0.0),
                 direction: Any = None, opacity_unit: float | None = None) -> None:
        arr = as_native_array(array, "brick")
        #: the whole volume's orientation; ``bounds`` stay in its index frame
        self.direction = orientation.as_direction(direction, "brick")
        self.opacity_unit = opacity_unit_value(opacity_unit, "brick")
        #: a brick of a label volume: its colours; of several channels: a brick of each
        self.label_colors: list | None = None
        self.channels: list | None = None
        self._array = arr
        self.stored = tuple((int(a), int(b)) for a, b in stored)
        self.owned = tuple((int(a), int(b)) for a, b in owned)
        self.dims = tuple(int(n) for n in dims)
        self.spacing = _triple(spacing, "brick spacing", positive=True)
        self.origin = _triple(origin, "brick origin", positive=False)
        expect = tuple(hi - lo for lo, hi in self.stored)
        if arr.shape[::-1] != expect:
            raise DataError(f"brick array of shape {arr.shape} does not match its stored box {self.stored}")
        for a, ((slo, shi), (olo, ohi), n) in enumerate(zip(self.stored, self.owned, self.dims)):
            if not (0 <= slo <= olo < ohi <= shi <= n):
                raise DataError(f"brick along {'xyz'[a]}: owned {olo}..{ohi} must lie inside stored "
                                f"{slo}..{shi} inside the domain 0..{n}")
        self._native = None

    @classmethod
    def of(cls, volume: "Volume", owned, shading: bool = True, preintegrate_step: float | None = None) -> "Brick":
        """A brick of an in-memory volume: a view of its array, never a copy."""
        stored = grow_box(owned, volume.dims, shading, preintegrate_step)
        (x0, x1), (y0, y1), (z0, z1) = stored
        b = cls(volume.array[z0:z1, y0:y1, x0:x1], stored, owned, volume.dims,
                volume.spacing, volume.origin, volume.direction, getattr(volume, "opacity_unit", None))
        b.label_colors = getattr(volume, "label_colors", None)
        members = getattr(volume, "channels", None)
        if members is not None:
            b.channels = [cls.of(c, owned, shading) for c in members]
        return b

    @property
    def array(self) -> np.ndarray:
        return self._array

    @property
    def dtype(self) -> np.dtype:
        return self._array.dtype

    @property
    def bounds(self):
        """Box of the owned region (low corner, high corner) in the volume's index
        frame (the world box when the volume is not oriented)."""
        lo = tuple(o + b[0] * s for o, b, s in zip(self.origin, self.owned, self.spacing))
        hi = tuple(o + (min(b[1], n - 1)) * s
                   for o, b, s, n in zip(self.origin, self.owned, self.spacing, self.dims))
        return lo, hi

    def native(self):
        if self._native is None:
            from .. import _native
            self._native = _native.VolumeHandle(aligned(self._array, self), self.spacing, self.origin,
                                                tuple(lo for lo, _ in self.stored), self.dims)
        return self._native

    def __repr__(self) -> str:
        return f"<Brick owned={self.owned} stored={self.stored} of dims={self.dims}>"

"""Data sources: the one interface behind every reader (shared/DESIGN.md §2).

A source knows ``dims``, ``dtype``, ``spacing``, ``origin`` and ``n_steps`` as
soon as it is opened (headers are validated then, before anything large is
allocated) and reads any sub-box of any time step with :meth:`Source.read`.
Boxes are ``((x0, x1), (y0, y1), (z0, z1))`` half-open voxel ranges; arrays come
back indexed ``[z, y, x]``.
"""

from __future__ import annotations

import contextlib
from typing import Iterator, Sequence

import numpy as np

from ..errors import DataError, DiaphaneError
from ..model.orientation import IDENTITY
from ..model.volume import Volume

Box = tuple[tuple[int, int], tuple[int, int], tuple[int, int]]


@contextlib.contextmanager
def library_errors(path: str, what: str) -> Iterator[None]:
    """Whatever a format's library raises on a damaged file (a tokenizer error, a
    decompression error, a KeyError from a broken index) becomes one
    :class:`DataError` naming the file; diaphane's own errors pass unchanged."""
    try:
        yield
    except DiaphaneError:
        raise
    except MemoryError:
        raise DataError(f"{path}: not enough memory to read this {what} (a damaged header may claim "
                        "absurd sizes)") from None
    except Exception as exc:  # noqa: BLE001 - the last line of defence against damaged files
        text = " ".join(str(exc).split())[:300] or type(exc).__name__
        raise DataError(f"{path}: cannot read this {what} (damaged or unsupported): "
                        f"{type(exc).__name__}: {text}") from None


def full_box(dims: Sequence[int]) -> Box:
    return ((0, int(dims[0])), (0, int(dims[1])), (0, int(dims[2])))


def check_box(box: Sequence[Sequence[int]] | None, dims: Sequence[int], where: str) -> Box:
    """Validate a box against ``dims``; ``None`` means the whole grid."""
    if box is None:
        return full_box(dims)
    try:
        b = tuple((int(lo), int(hi)) for lo, hi in box)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{where}: box must be ((x0, x1), (y0, y1), (z0, z1)), got {box!r}") from exc
    if len(b) != 3:
        raise DataError(f"{where}: box must have 3 axes, got {box!r}")
    for axis, ((lo, hi), n) in enumerate(zip(b, dims)):
        if not 0 <= lo < hi <= n:
            raise DataError(f"{where}: box {box!r} is outside the grid along {'xyz'[axis]} "
                            f"(size {n})")
    return b  # type: ignore[return-value]


class Source:
    """Base class of readers.  Subclasses set the attributes and implement ``_read``."""

    #: short format name, e.g. ``"raw"``, ``"npy"``, ``"nifti"``
    format: str = "?"
    #: the length opacity is given per (None: ``min(spacing)``; a coarse pyramid level: level 0's)
    opacity_unit: float | None = None

    def __init__(self, path: str, dims: Sequence[int], dtype: np.dtype,
                 spacing: Sequence[float] = (1.0, 1.0, 1.0),
                 origin: Sequence[float] = (0.0, 0.0, 0.0), n_steps: int = 1) -> None:
        self.path = str(path)
        self.dims = tuple(int(d) for d in dims)
        self.dtype = np.dtype(dtype)
        self.spacing = tuple(float(s) for s in spacing)
        self.origin = tuple(float(o) for o in origin)
        self.n_steps = int(n_steps)
        #: orientation (DESIGN §6): rows of an orthonormal matrix whose columns are the world
        #: directions of the index axes; identity unless the header says otherwise
        self.direction = IDENTITY
        #: "CT", "MR", ... when the file says; None otherwise
        self.modality: str | None = None

    @property
    def nbytes(self) -> int:
        """Bytes of one time step."""
        nx, ny, nz = self.dims
        return nx * ny * nz * self.dtype.itemsize

    def read(self, box: Sequence[Sequence[int]] | None = None, t: int = 0) -> np.ndarray:
        """Read a sub-box of time step ``t`` as an array indexed ``[z, y, x]``.

        Memory-mapped and chunked formats read only the requested voxels; the
        result may be a read-only view of a memory map.
        """
        b = check_box(box, self.dims, self.path)
        if not 0 <= int(t) < self.n_steps:
            raise DataError(f"{self.path}: time step {t} out of range (0..{self.n_steps - 1})")
        with library_errors(self.path, f"{self.format} file"):
            return self._read(b, int(t))

    def read_brick(self, box: Sequence[Sequence[int]] | None = None, t: int = 0) -> np.ndarray:
        """Read a sub-box into a compact array of its own (what a rank of a
        distributed run keeps): its memory is about the box, not the volume."""
        arr = self.read(box, t)
        with library_errors(self.path, f"{self.format} file"):
            return np.ascontiguousarray(arr)

    def _read(self, box: Box, t: int) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def volume(self, t: int = 0) -> Volume:
        """The whole time step ``t`` as a :class:`Volume` (memory-mapped where possible)."""
        import os
        return Volume(self.read(None, t), self.spacing, self.origin, self.direction, source=self,
                      name=os.path.basename(self.path.rstrip("/")) or self.path, opacity_unit=self.opacity_unit)

    def __repr__(self) -> str:
        return (f"<{type(self).__name__} {self.path!r} dims={self.dims} dtype={self.dtype} "
                f"spacing={self.spacing} steps={self.n_steps}>")

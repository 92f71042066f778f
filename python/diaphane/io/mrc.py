"""MRC / CCP4 maps (``.mrc``, ``.map``, ``.ccp4``, ``.rec``), through mrcfile.

The data are memory-mapped (``mrcfile.mmap``), so reads are views of the map.
The file stores sections of rows of columns; ``mapc``/``mapr``/``maps`` say
which of x, y, z each is, and a permuted map is read through a transposed
view (no copy).  Spacing is the voxel size (Å, the header's cell over its
sampling), the origin the header's ``origin`` (or ``nxstart`` ... times the
voxel size when that is zero).  A volume stack (4D) gives time steps.
Headers are validated by mrcfile; a file shorter than its header says is an
error naming both sizes.
"""

from __future__ import annotations

import os
import warnings
from typing import Any

import numpy as np

from ..errors import DataError
from ._common import MappedSource, check_dims, check_dtype, need, require_file

EXTENSIONS = (".mrc", ".map", ".ccp4", ".rec", ".mrcs")


def _mmap(path: str):
    mrcfile = need("mrcfile", "MRC")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # mrcfile warns about a damaged header instead of failing
            return mrcfile.mmap(path, mode="r")
    except Exception as exc:  # mrcfile raises ValueError, warnings, OSError for broken files
        raise DataError(f"{path}: not a readable MRC file: {exc}") from None


class MrcSource(MappedSource):
    """An MRC map, memory-mapped.

    Parameters
    ----------
    path : str
    spacing, origin : (x, y, z), optional
        Override the header (Å).
    """

    format = "mrc"

    def __init__(self, path: str, *, spacing: Any = None, origin: Any = None) -> None:
        path = os.fspath(path)
        require_file(path)
        with _mmap(path) as mrc:
            h = mrc.header
            data = mrc.data
            if data is None or data.ndim not in (3, 4):
                shape = None if data is None else data.shape
                raise DataError(f"{path}: wrong number of dims: an MRC volume needs 3 (or 4, a volume stack) "
                                f"dims, got {shape}")
            dt = check_dtype(path, np.dtype(data.dtype))
            order = [int(h.mapc) - 1, int(h.mapr) - 1, int(h.maps) - 1]   # file axes (fast..slow) -> x/y/z
            if sorted(order) != [0, 1, 2]:
                raise DataError(f"{path}: mapc/mapr/maps {[o + 1 for o in order]} is not a permutation of 1, 2, 3")
            vs = mrc.voxel_size
            size = [float(vs.x), float(vs.y), float(vs.z)]
            size = [s if s > 0 and np.isfinite(s) else 1.0 for s in size]
            org = [float(h.origin.x), float(h.origin.y), float(h.origin.z)]
            if not any(org):
                start = [int(h.nxstart), int(h.nystart), int(h.nzstart)]
                org = [st * sz for st, sz in zip(start, size)]
            shape = data.shape
            offset = int(data.offset) if hasattr(data, "offset") else int(1024 + h.nsymbt)
        c_shape = tuple(shape)
        spatial = c_shape[-3:]                # (slow, medium, fast) file axes
        by_axis = {order[2 - i]: n for i, n in enumerate(spatial)}   # world axis -> size
        dims, _ = check_dims(path, [by_axis[0], by_axis[1], by_axis[2]])
        n_steps = c_shape[0] if len(c_shape) == 4 else 1
        super().__init__(path, dims, dt, size, org, n_steps, spacing_override=spacing, origin_override=origin,
                         info={"axis_order": "".join("xyz"[o] for o in order), "mode": int(h.mode)})
        self._order = order
        self._set_map(path, dt, offset, c_shape)

    def _mapped(self) -> np.ndarray:
        mm = super()._mapped()   # [t, slow, medium, fast] in the file's axis order
        if self._order == [0, 1, 2]:
            return mm
        # file axis i (fast = 0) holds world axis order[i]; the view must be [t, z, y, x]
        pos = {w: 3 - i for i, w in enumerate(self._order)}        # world axis -> array axis
        return mm.transpose(0, pos[2], pos[1], pos[0])

    def read_brick(self, box=None, t: int = 0) -> np.ndarray:
        if self._order != [0, 1, 2]:   # a permuted map: the plain-read path assumes x fastest
            return np.ascontiguousarray(self.read(box, t))
        return super().read_brick(box, t)

"""HDF5 files through h5py.

The volume is one dataset, ``[z, y, x]`` or ``[t, z, y, x]``; choose it with
``dataset=`` or the form ``"file.h5:/path/in/file"``.  Without either, the file
must hold exactly one 3D/4D dataset; otherwise a :class:`DataError` lists the
candidates.  Spacing and origin come from the dataset's attributes
``spacing`` / ``origin`` in (x, y, z) order, or ``element_size_um`` in the
dataset's (z, y, x) order.

Each read opens the file and slices the dataset, so only the chunks of the
box are read and decompressed.  gzip chunks need nothing more; zstd, blosc and
lz4 chunks need the ``hdf5plugin`` package, which registers those filters when
it is installed.
"""

from __future__ import annotations

import os
from typing import Any

from ..errors import DataError
from ._common import (ReaderSource, check_dtype, dims_from_shape, geometry_from_attrs, need,
                      pick_array, require_file, split_inner_path, to_native)

EXTENSIONS = (".h5", ".hdf5", ".hdf", ".he5")


def _open(path: str):
    h5py = need("h5py", "HDF5")
    _filters()
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise DataError(f"{path}: not a readable HDF5 file: {exc}") from None


def _filters() -> None:
    """Register the compression filters of ``hdf5plugin`` (zstd, blosc, lz4) when installed."""
    from .._optional import installed, require
    if installed("hdf5plugin"):
        require("hdf5plugin")  # importing it registers the filters with HDF5


class Hdf5Source(ReaderSource):
    """One dataset of an HDF5 file.

    Parameters
    ----------
    path : str
        The file, or ``"file.h5:/path/in/file"``.
    dataset : str, optional
        Path of the dataset in the file.
    spacing, origin : (x, y, z), optional
        Override the attributes.
    """

    format = "hdf5"

    def __init__(self, path: str, *, dataset: str | None = None, spacing: Any = None,
                 origin: Any = None) -> None:
        h5py = need("h5py", "HDF5")
        path, inner = split_inner_path(os.fspath(path), EXTENSIONS)
        dataset = dataset if dataset is not None else inner
        require_file(path)
        with _open(path) as f:
            if dataset is None:
                found: dict[str, tuple] = {}
                f.visititems(lambda name, obj: found.__setitem__("/" + name, obj.shape)
                             if isinstance(obj, h5py.Dataset) else None)
                dataset = pick_array(path, found, "dataset", "dataset")
            obj = f.get(dataset)
            if not isinstance(obj, h5py.Dataset):
                raise DataError(f"{path}: no dataset {dataset!r} in the file")
            check_dtype(path, obj.dtype)
            dims, n_steps = dims_from_shape(path, obj.shape)
            sp, org = geometry_from_attrs(path, obj.attrs)
            name, ndim = obj.name, obj.ndim
        super().__init__(path, dims, obj.dtype, sp or (1.0, 1.0, 1.0), org or (0.0, 0.0, 0.0),
                         n_steps, spacing_override=spacing, origin_override=origin,
                         info={"dataset": name})
        self.dataset = name
        self._four_d = ndim == 4

    def _read(self, box, t):
        (x0, x1), (y0, y1), (z0, z1) = box
        index = (slice(z0, z1), slice(y0, y1), slice(x0, x1))
        with _open(self.path) as f:
            ds = f[self.dataset]
            return to_native(ds[(t,) + index] if self._four_d else ds[index])

"""Zarr stores (format 2 or 3) through zarr-python 3.

The volume is one array, ``[z, y, x]`` or ``[t, z, y, x]``.  A store that is a
group needs ``array=`` (or ``"store.zarr:/path"``) unless it holds exactly one
3D/4D array (at any depth); otherwise a :class:`DataError` lists the
candidates.  An OME-Zarr (NGFF) multiscale image is read by :mod:`.omezarr`
(its levels, channels and placement); ``level=`` other than 0 here says so.
Spacing and origin of a plain array come from its attributes as for HDF5.

Reads slice the array, so only the chunks of the box are decompressed.
"""

from __future__ import annotations

import os
from typing import Any

from ..errors import DataError, DataFileNotFound
from ._common import (ReaderSource, check_dtype, dims_from_shape, geometry_from_attrs, need,
                      pick_array, split_inner_path, to_native)

EXTENSIONS = (".zarr",)


def _members(group) -> list:
    """``(path, node)`` of everything below ``group`` (zarr 3 API, or zarr 2's)."""
    if hasattr(group, "members"):
        return list(group.members(max_depth=None))
    found: list = []
    group.visititems(lambda name, obj: found.append((name, obj)))
    return found


def _open(path: str, array: str | None, level: int | None = None):
    """The array node (``level`` other than 0 is refused: a plain store has one)."""
    zarr = need("zarr", "Zarr")
    try:
        node = zarr.open(path, mode="r")
    except Exception as exc:  # zarr raises many types for a broken store
        raise DataError(f"{path}: not a readable Zarr store: {exc}") from None
    if level not in (None, 0):
        raise DataError(f"{path}: level={level} needs an OME-Zarr multiscale image; this store has no "
                        "multiscales metadata (write one with `diaphane pyramid`)")
    if isinstance(node, zarr.Group):
        if array is None:
            found = {name: tuple(obj.shape) for name, obj in _members(node)
                     if isinstance(obj, zarr.Array)}
            array = pick_array(path, found, "array", "array")
        try:
            node = node[array.strip("/")]
        except KeyError:
            raise DataError(f"{path}: no array {array!r} in the store") from None
        if not isinstance(node, zarr.Array):
            raise DataError(f"{path}: {array!r} is a group, not an array")
    elif array not in (None, "", "/"):
        raise DataError(f"{path}: the store is a single array; array={array!r} does not apply")
    return node


class ZarrSource(ReaderSource):
    """One array of a Zarr store.

    Parameters
    ----------
    path : str
        The store folder, or ``"store.zarr:/path/in/store"``.
    array : str, optional
        Path of the array inside a group.
    level : int, optional
        Only 0 (a plain store has one level; NGFF images open with :mod:`.omezarr`).
    spacing, origin : (x, y, z), optional
        Override the attributes.
    """

    format = "zarr"

    def __init__(self, path: str, *, array: str | None = None, level: int | None = None, spacing: Any = None,
                 origin: Any = None) -> None:
        path, inner = split_inner_path(os.fspath(path), EXTENSIONS)
        array = array if array is not None else inner
        if not os.path.exists(path):
            raise DataFileNotFound(f"{path}: store does not exist")
        node = _open(path, array, level)
        check_dtype(path, node.dtype)
        dims, n_steps = dims_from_shape(path, node.shape)
        sp, org = geometry_from_attrs(path, node.attrs)
        super().__init__(path, dims, node.dtype, sp or (1.0, 1.0, 1.0), org or (0.0, 0.0, 0.0),
                         n_steps, spacing_override=spacing, origin_override=origin,
                         info={"array": node.path or "/"})
        self.array_path = node.path
        self._four_d = len(node.shape) == 4
        self._cache["node"] = node

    def _node(self):
        node = self._cache.get("node")
        if node is None:
            node = self._cache["node"] = _open(self.path, self.array_path or None)
        return node

    def _read(self, box, t):
        (x0, x1), (y0, y1), (z0, z1) = box
        index = (slice(z0, z1), slice(y0, y1), slice(x0, x1))
        node = self._node()
        return to_native(node[(t,) + index] if self._four_d else node[index])

"""OME-Zarr images (OME-NGFF 0.4 on Zarr v2, 0.5 on Zarr v3), through zarr-python.

The group's ``multiscales`` metadata (``attrs["multiscales"]`` in 0.4,
``attrs["ome"]["multiscales"]`` in 0.5) lists the resolution levels, finest
first, and the axes: up to five of ``t`` (time), ``c`` (channel) and the
spatial ``z``, ``y``, ``x``, in that order.  The level is chosen with
``level=`` or, by default, as the finest one whose time step fits a memory
``budget`` (level 0 whenever it fits).  A time axis gives time steps; a
channel axis gives channels (``channel=`` picks one; with several and none
picked, the source holds them all and :meth:`Source.read_channels` reads them).

Spacing and origin come from the level's ``coordinateTransformations``
(``scale`` then ``translation``, in axis order), composed with the
multiscale's own when it has one.  Coarse levels keep the NGFF convention
(DESIGN §6): their first voxel centre is offset by the translation the writer
gives them.  Reads slice the level's array, so only the chunks of the box are
decompressed.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from ..errors import DataError, DataFileNotFound
from ..model.orientation import as_direction
from ._common import ReaderSource, box_nbytes, check_dims, check_dtype, need, physical_memory, to_native

EXTENSIONS = (".ome.zarr",)

#: default memory budget for one time step of the chosen level (bytes)
DEFAULT_BUDGET = 2 << 30


def multiscales_of(attrs: Any) -> list | None:
    """The ``multiscales`` list of a group's attributes (NGFF 0.4 or 0.5), or None."""
    try:
        ome = attrs.get("ome") if hasattr(attrs, "get") else None
        ms = ome.get("multiscales") if isinstance(ome, dict) else attrs.get("multiscales")
    except (AttributeError, TypeError):
        return None
    return ms if isinstance(ms, list) and ms else None


def is_ome_zarr(path: str) -> bool:
    """Whether the folder is a Zarr group with NGFF multiscales metadata."""
    import json
    for name, key in (("zarr.json", "attributes"), (".zattrs", None)):
        f = os.path.join(path, name)
        if os.path.isfile(f):
            try:
                with open(f, encoding="utf-8") as fh:
                    meta = json.load(fh)
            except (OSError, ValueError):
                return False
            attrs = meta.get(key, {}) if key and isinstance(meta, dict) else meta
            return isinstance(attrs, dict) and multiscales_of(attrs) is not None
    return False


def _transform(path: str, transforms: Any, n: int, where: str) -> tuple[np.ndarray, np.ndarray]:
    scale, shift = np.ones(n), np.zeros(n)
    for t in transforms or []:
        if not isinstance(t, dict) or t.get("type") not in ("scale", "translation", "identity"):
            raise DataError(f"{path}: unsupported coordinate transformation in {where}: {t!r}")
        if t["type"] == "identity":
            continue
        v = t.get(t["type"])
        try:
            v = np.asarray(v, np.float64)
        except (TypeError, ValueError):
            v = None
        if v is None or v.shape != (n,) or not np.all(np.isfinite(v)):
            raise DataError(f"{path}: {t['type']} of {where} must be {n} finite numbers, got {t.get(t['type'])!r}")
        if t["type"] == "scale":
            scale, shift = scale * v, shift * v
        else:
            shift = shift + v
    return scale, shift


def placement(path: str, m: Any) -> list[tuple[str, tuple, tuple]]:
    """``(level path, spacing, origin)`` in x, y, z of every dataset of one
    multiscale ``m``: the level's transformations composed with the multiscale's."""
    axes = [a.get("name") if isinstance(a, dict) else a for a in m.get("axes") or ["z", "y", "x"]]
    datasets = m.get("datasets")
    if not isinstance(datasets, list) or not all(isinstance(d, dict) and "path" in d for d in datasets):
        raise DataError(f"{path}: multiscales 'datasets' must list the levels with their 'path'")
    if not {"z", "y", "x"} <= set(axes):
        raise DataError(f"{path}: wrong number of dims: a volume needs the axes z, y and x, got {axes}")
    idx = [axes.index(a) for a in "xyz"]
    s2, t2 = _transform(path, m.get("coordinateTransformations"), len(axes), "the multiscale")
    out = []
    for k, d in enumerate(datasets):
        scale, shift = _transform(path, d.get("coordinateTransformations"), len(axes), f"level {k} ({d['path']})")
        scale, shift = scale * s2, shift * s2 + t2
        out.append((str(d["path"]), tuple(float(v) for v in scale[idx]), tuple(float(v) for v in shift[idx])))
    return out


class OmeZarrSource(ReaderSource):
    """One resolution level of an OME-Zarr image.

    Parameters
    ----------
    path : str
        The image group (a folder, often ``NAME.ome.zarr``).
    level : int, optional
        Resolution level (0 is the finest).  Default: the finest whose time step
        fits ``budget``.
    budget : int, optional
        Bytes one time step of the chosen level may take (default 2 GiB, at most
        a quarter of physical memory).
    channel : int, optional
        The channel to read when the image has a channel axis.
    spacing, origin : (x, y, z), optional
        Override the metadata.
    """

    format = "ome-zarr"

    def __init__(self, path: str, *, level: Any = None, budget: Any = None, channel: Any = None,
                 spacing: Any = None, origin: Any = None) -> None:
        zarr = need("zarr", "OME-Zarr")
        path = os.fspath(path)
        if not os.path.isdir(path):
            raise DataFileNotFound(f"{path}: OME-Zarr image folder does not exist")
        try:
            group = zarr.open_group(path, mode="r")
            ms = multiscales_of(dict(group.attrs))
        except Exception as exc:  # zarr raises many types for a broken store
            raise DataError(f"{path}: not a readable Zarr group: {exc}") from None
        if ms is None:
            raise DataError(f"{path}: no OME-NGFF 'multiscales' metadata in the group")
        m = ms[0]
        if not isinstance(m, dict):
            raise DataError(f"{path}: multiscales[0] must be an object")
        axes = [a.get("name") if isinstance(a, dict) else a for a in m.get("axes") or []]
        datasets = m.get("datasets")
        if not isinstance(datasets, list) or not datasets or not all(isinstance(d, dict) and "path" in d
                                                                      for d in datasets):
            raise DataError(f"{path}: multiscales 'datasets' must list the levels with their 'path'")
        if not axes or len(set(axes)) != len(axes) or any(a not in "tczyx" for a in axes if isinstance(a, str)) \
                or not all(isinstance(a, str) for a in axes):
            raise DataError(f"{path}: unsupported axes {axes!r} (t, c, z, y, x)")
        if not {"z", "y", "x"} <= set(axes):
            raise DataError(f"{path}: wrong number of dims: a volume needs the axes z, y and x, got {axes}")
        self.axes, self.levels = axes, len(datasets)
        arrays = [self._array(group, d["path"], path, len(axes)) for d in datasets]
        k = self._choose(path, arrays, axes, level, budget, channel)
        arr = arrays[k]
        check_dtype(path, arr.dtype)
        shape = dict(zip(axes, arr.shape))
        dims, _ = check_dims(path, [shape["x"], shape["y"], shape["z"]])
        n_steps = shape.get("t", 1)
        n_channels = shape.get("c", 1)
        if channel is not None:
            try:
                channel = int(channel)
            except (TypeError, ValueError):
                raise DataError(f"{path}: channel must be an integer, got {channel!r}") from None
            if "c" not in axes or not 0 <= channel < n_channels:
                raise DataError(f"{path}: no channel {channel}: the image has {n_channels} channel(s)")
        placed = placement(path, m)
        _, level_spacing, level_origin = placed[k]
        super().__init__(path, dims, arr.dtype, level_spacing, level_origin, n_steps, spacing_override=spacing,
                         origin_override=origin,
                         info={"level": k, "levels": self.levels, "level_path": datasets[k]["path"],
                               "axes": "".join(axes), "channels": n_channels,
                               "ngff": "0.5" if "ome" in group.attrs else str(m.get("version", "0.4"))})
        self.level, self.channel, self.n_channels = k, channel, n_channels
        # NGFF 0.4/0.5 has no rotation: diaphane's pyramids keep an oriented
        # volume's direction in their own attributes (io.pyramid.write_pyramid)
        extra = group.attrs.get("diaphane")
        if isinstance(extra, dict) and extra.get("direction") is not None:
            self.direction = as_direction(extra["direction"], f"{path}: attribute diaphane.direction")
        #: the image's level paths, finest first (what :class:`~diaphane.io.pyramid.Levels` walks)
        self.pyramid = tuple(str(d["path"]) for d in datasets)
        if k > 0 and spacing is None:  # a coarse level is as opaque as level 0 (DESIGN §6)
            self.opacity_unit = float(min(placed[0][1]))
        self._options = {"channel": channel}
        self._cache["array"] = arr
        self._level_path = datasets[k]["path"]
        #: voxels fetched from the store by reads (for tests: a box reads only its chunks)
        self.fetched = 0

    def at_level(self, k: int) -> "OmeZarrSource":
        """Level ``k`` of the same image (the same channel), as a source of its own."""
        return OmeZarrSource(self.path, level=k, **self._options)

    @staticmethod
    def _array(group, name: str, path: str, ndim: int):
        zarr = need("zarr", "OME-Zarr")
        try:
            a = group[str(name).strip("/")]
        except (KeyError, ValueError, OSError) as exc:
            raise DataError(f"{path}: no level array {name!r} in the group ({exc})") from None
        except Exception as exc:
            raise DataError(f"{path}: level array {name!r} is not readable: {exc}") from None
        if not isinstance(a, zarr.Array):
            raise DataError(f"{path}: level {name!r} is not an array")
        if a.ndim != ndim:
            raise DataError(f"{path}: level {name!r} has {a.ndim} dims but the axes name {ndim}")
        return a

    @staticmethod
    def _choose(path, arrays, axes, level, budget, channel) -> int:
        if level is not None:
            try:
                k = int(level)
            except (TypeError, ValueError):
                raise DataError(f"{path}: level must be an integer, got {level!r}") from None
            if not 0 <= k < len(arrays):
                raise DataError(f"{path}: no level {k}: the image has levels 0..{len(arrays) - 1}")
            return k
        mem = physical_memory()
        limit = int(budget) if budget is not None else min(DEFAULT_BUDGET, (mem or DEFAULT_BUDGET * 4) // 4)
        for k, a in enumerate(arrays):
            shape = dict(zip(axes, a.shape))
            chans = 1 if channel is not None else shape.get("c", 1)
            nbytes = shape["x"] * shape["y"] * shape["z"] * chans * a.dtype.itemsize
            if nbytes <= limit:
                return k
        raise DataError(f"{path}: even the coarsest of {len(arrays)} levels needs more than the memory budget "
                        f"of {limit} bytes; give level= or a larger budget=")

    def _node(self):
        a = self._cache.get("array")
        if a is None:
            zarr = need("zarr", "OME-Zarr")
            a = self._cache["array"] = self._array(zarr.open_group(self.path, mode="r"), self._level_path,
                                                   self.path, len(self.axes))
        return a

    def _index(self, box, t: int, c: int | None):
        (x0, x1), (y0, y1), (z0, z1) = box
        pick = {"t": t, "c": c, "z": slice(z0, z1), "y": slice(y0, y1), "x": slice(x0, x1)}
        return tuple(pick[a] for a in self.axes)

    def _read(self, box, t):
        if self.n_channels > 1 and self.channel is None:
            raise DataError(f"{self.path}: the image has {self.n_channels} channels; choose one with channel= "
                            "or read them all with read_channels()")
        try:
            out = np.asarray(self._node()[self._index(box, t, self.channel or 0 if "c" in self.axes else None)])
        except Exception as exc:
            raise DataError(f"{self.path}: cannot read level {self.level}: {exc}") from None
        self.fetched += out.size
        return to_native(out)

    def read_channels(self, box=None, t: int = 0) -> np.ndarray:
        """Every channel of a box, ``[c, z, y, x]``."""
        from .base import check_box
        b = check_box(box, self.dims, self.path)
        from ._common import guard_memory
        guard_memory(self.path, box_nbytes(b, self.dtype) * self.n_channels, f"reading box {b} of every channel")
        index = self._index(b, t, slice(None))
        try:
            out = np.asarray(self._node()[index])
        except Exception as exc:
            raise DataError(f"{self.path}: cannot read level {self.level}: {exc}") from None
        self.fetched += out.size
        if "c" not in self.axes:
            return to_native(out)[np.newaxis]
        return to_native(out)

"""NetCDF files (``.nc``; netCDF-4 and classic), through xarray.

The volume is one variable: ``variable=`` or ``"file.nc:name"``, or the only
variable with three or four dimensions.  Its last three dimensions are z, y,
x (in the file's order, e.g. ``level, lat, lon``); a fourth, leading one
(``time`` or any other) gives time steps.  A dimension's coordinate variable
gives its spacing and origin when it is regular (evenly spaced within 1e-5
of a step); one that runs downwards (latitudes from north to south) becomes a
flipped axis of the volume's orientation, with the data used as they are.
Irregular coordinates are refused with an error naming the axis; a
dimension without coordinates has spacing 1 and origin 0.

Reads index the variable lazily, so only the slab of the box is read.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from ..errors import DataError
from ._common import ReaderSource, check_dims, check_dtype, need, pick_array, require_file, split_inner_path, \
    to_native

EXTENSIONS = (".nc", ".nc4", ".netcdf", ".cdf")


def _open(path: str):
    xr = need("xarray", "NetCDF")
    need("netCDF4", "NetCDF")
    try:
        return xr.open_dataset(path, engine="netcdf4", mask_and_scale=True, decode_times=False, cache=False)
    except Exception as exc:  # the netCDF library raises many types for a broken file
        raise DataError(f"{path}: not a readable NetCDF file: {exc}") from None


def _axis(path: str, ds, dim: str, n: int) -> tuple[float, float, float]:
    """(spacing, origin, sign) of one dimension from its coordinate variable."""
    if dim not in ds.coords or n < 2:
        return 1.0, 0.0, 1.0
    try:
        c = np.asarray(ds.coords[dim].values, np.float64)
    except (TypeError, ValueError):
        raise DataError(f"{path}: the coordinates of dimension {dim!r} are not numbers") from None
    if c.shape != (n,) or not np.all(np.isfinite(c)):
        raise DataError(f"{path}: the coordinates of dimension {dim!r} are not {n} finite numbers")
    d = np.diff(c)
    step = float(d.mean())
    if step == 0 or np.abs(d - step).max() > 1e-5 * abs(step):
        raise DataError(f"{path}: the coordinates of dimension {dim!r} are not evenly spaced (steps from "
                        f"{d.min():g} to {d.max():g}): a regular grid is needed")
    return abs(step), float(c[0]), 1.0 if step > 0 else -1.0


class NetcdfSource(ReaderSource):
    """One variable of a NetCDF file.

    Parameters
    ----------
    path : str
        The file, or ``"file.nc:variable"``.
    variable : str, optional
        The variable's name.
    spacing, origin : (x, y, z), optional
        Override the coordinates.
    """

    format = "netcdf"

    def __init__(self, path: str, *, variable: str | None = None, spacing: Any = None,
                 origin: Any = None) -> None:
        path, inner = split_inner_path(os.fspath(path), EXTENSIONS)
        variable = variable if variable is not None else inner
        require_file(path)
        ds = _open(path)
        try:
            if variable is None:
                found = {str(k): tuple(v.shape) for k, v in ds.data_vars.items()}
                variable = pick_array(path, found, "variable", "variable")
            if variable not in ds.data_vars:
                raise DataError(f"{path}: no variable {variable!r} in the file (variables: "
                                f"{', '.join(map(str, ds.data_vars)) or 'none'})")
            var = ds[variable]
            if var.ndim not in (3, 4):
                raise DataError(f"{path}: wrong number of dims: variable {variable!r} has dimensions "
                                f"{var.dims}; a volume needs 3 (z, y, x) or 4 (time, z, y, x)")
            dt = check_dtype(path, np.dtype(var.dtype))
            if dt == np.float64 and np.dtype(var.encoding.get("dtype", dt)) != np.float64:
                dt = np.dtype(np.float32)  # integers decoded through _FillValue / scale_factor
            shape = dict(zip(var.dims, var.shape))
            zdim, ydim, xdim = var.dims[-3:]
            dims, _ = check_dims(path, [shape[xdim], shape[ydim], shape[zdim]])
            geo = [_axis(path, ds, d, shape[d]) for d in (xdim, ydim, zdim)]
            n_steps = var.shape[0] if var.ndim == 4 else 1
            units = {d: str(ds.coords[d].attrs.get("units", "")) for d in (xdim, ydim, zdim) if d in ds.coords}
        finally:
            ds.close()
        sign = [g[2] for g in geo]
        axes = np.diag([g[0] * s for g, s in zip(geo, sign)]) if min(sign) < 0 else None
        super().__init__(path, dims, dt, [g[0] for g in geo], [g[1] for g in geo], n_steps,
                         spacing_override=spacing, origin_override=origin, axes=axes,
                         info={"variable": variable, "dimensions": list(var.dims), "units": units})
        self.variable = variable
        self._four_d = var.ndim == 4
        #: voxels fetched by reads (for tests: a box reads only its slab)
        self.fetched = 0

    def _read(self, box, t):
        (x0, x1), (y0, y1), (z0, z1) = box
        index = (slice(z0, z1), slice(y0, y1), slice(x0, x1))
        ds = self._cache.get("ds")
        if ds is None:
            ds = self._cache["ds"] = _open(self.path)
        try:
            var = ds[self.variable]
            out = np.asarray(var[((t,) if self._four_d else ()) + index].values)
        except DataError:
            raise
        except Exception as exc:
            raise DataError(f"{self.path}: cannot read variable {self.variable!r}: {exc}") from None
        self.fetched += out.size
        return to_native(out).astype(self.dtype, copy=False)

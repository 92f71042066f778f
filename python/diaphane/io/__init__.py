"""Readers: one :class:`~diaphane.io.base.Source` per file format, and the dispatch.

>>> from diaphane.io import open_volume, open_source
>>> vol = open_volume("head.nrrd")                          # doctest: +SKIP
>>> src = open_source("scan.h5:/entry/data")                # doctest: +SKIP
>>> brick = src.read(((0, 64), (0, 64), (32, 96)), t=0)     # doctest: +SKIP

The format is found from the file name's extension, or from a folder's content
(Zarr metadata, DICOM files), unless ``format=`` names it.  :data:`FORMATS` is
the table of formats: name, reader class, extensions, the options the reader
takes (every reader also takes ``spacing=`` and ``origin=`` overrides, in
(x, y, z) order) and the package it needs.  Tests and ``diaphane info`` iterate
it; adding a format is adding a row.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Callable

from ..errors import DataError, DataFileNotFound
from ..model.volume import Volume
from ._common import DataWarning
from .base import Box, Source, check_box, full_box, library_errors
from .den import DenSource
from .dicom import DicomSource
from .hdf5 import Hdf5Source
from .inv3 import Inv3Source
from .metaimage import MetaImageSource
from .mrc import MrcSource
from .netcdf import NetcdfSource
from .nifti import NiftiSource
from .npy import NpySource
from .nrrd import NrrdSource
from .omezarr import OmeZarrSource, is_ome_zarr
from .raw import RawSource
from .tiff import TiffSource, is_tiff_folder
from .zarr import ZarrSource

__all__ = ["FORMATS", "Format", "open_source", "open_volume", "detect_format", "Source", "Box",
           "check_box", "full_box", "DataWarning", "RawSource", "NpySource", "NrrdSource",
           "NiftiSource", "Hdf5Source", "ZarrSource", "DicomSource", "Inv3Source", "DenSource", "OmeZarrSource",
           "TiffSource", "NetcdfSource", "MrcSource", "MetaImageSource"]

#: options every reader takes
COMMON_OPTIONS = ("spacing", "origin")


def _is_zarr_folder(path: str) -> bool:
    return any(os.path.exists(os.path.join(path, n)) for n in ("zarr.json", ".zarray", ".zgroup"))


def _is_dicom_folder(path: str, probe: int = 20) -> bool:
    """Whether one of the first files of the folder has the DICOM preamble."""
    names = sorted(n for n in os.listdir(path) if os.path.isfile(os.path.join(path, n)))
    for name in names[:probe]:
        with open(os.path.join(path, name), "rb") as f:
            if f.read(132)[128:] == b"DICM":
                return True
    return False


@dataclass(frozen=True)
class Format:
    """One row of the format table.

    Attributes
    ----------
    name : str
        Value of ``format=``.
    reader : type
        The :class:`~diaphane.io.base.Source` subclass; called as
        ``reader(path, **options)``.
    extensions : tuple of str
        Lower-case file name endings (``".nii.gz"``).
    options : tuple of str
        Options the reader takes besides :data:`COMMON_OPTIONS`.
    description : str
    requires : str or None
        Python package needed (import name), or None.
    aliases : tuple of str
        Other accepted values of ``format=``.
    folder : callable or None
        ``folder(path) -> bool`` recognises a folder of this format.
    """

    name: str
    reader: type
    extensions: tuple[str, ...]
    options: tuple[str, ...]
    description: str
    requires: str | None = None
    aliases: tuple[str, ...] = ()
    folder: Callable[[str], bool] | None = None

    @property
    def all_options(self) -> tuple[str, ...]:
        """``options`` plus the ``spacing`` / ``origin`` overrides every reader takes."""
        return self.options + COMMON_OPTIONS

    @property
    def available(self) -> bool:
        """Whether the package the reader needs is installed."""
        import importlib.util
        return self.requires is None or importlib.util.find_spec(self.requires) is not None


#: every format, by name
FORMATS: dict[str, Format] = {f.name: f for f in (
    Format("raw", RawSource, (".raw",), ("dims", "dtype", "byte_order", "offset"),
           "raw voxels, x fastest, with a JSON sidecar NAME.json or options"),
    Format("npy", NpySource, (".npy",), (), "NumPy .npy, [z, y, x] or [t, z, y, x]"),
    Format("nrrd", NrrdSource, (".nrrd", ".nhdr"), (), "NRRD, attached or detached",
           requires="nrrd"),
    Format("nifti", NiftiSource, (".nii", ".nii.gz"), (), "NIfTI-1/2, 3D or 4D",
           requires="nibabel", aliases=("nii",)),
    Format("hdf5", Hdf5Source, (".h5", ".hdf5", ".hdf", ".he5"), ("dataset",),
           "one dataset of an HDF5 file ('file.h5:/path' works too)", requires="h5py",
           aliases=("h5",)),
    Format("ome-zarr", OmeZarrSource, (".ome.zarr",), ("level", "budget", "channel"),
           "an OME-Zarr image (NGFF 0.4/0.5 multiscales on Zarr v2/v3): a level, channels, physical scale",
           requires="zarr", aliases=("ngff", "omezarr"), folder=is_ome_zarr),
    Format("zarr", ZarrSource, (".zarr",), ("array", "level"),
           "one array of a Zarr v2/v3 store ('store.zarr:/path' works too)", requires="zarr",
           folder=_is_zarr_folder),
    Format("dicom", DicomSource, (".dcm",), ("series",), "a folder of DICOM slices of one series",
           requires="pydicom", aliases=("dcm",), folder=_is_dicom_folder),
    Format("tiff", TiffSource, (".tif", ".tiff"), ("channel",),
           "a multi-page TIFF stack (ImageJ, OME-TIFF) or a folder of 2D TIFF slices", requires="tifffile",
           aliases=("tif",), folder=is_tiff_folder),
    Format("netcdf", NetcdfSource, (".nc", ".nc4", ".netcdf", ".cdf"), ("variable",),
           "one variable of a NetCDF file ('file.nc:variable' works too), time as a series",
           requires="xarray", aliases=("nc",)),
    Format("mrc", MrcSource, (".mrc", ".map", ".ccp4", ".rec", ".mrcs"), (), "MRC/CCP4 map (cryo-EM)",
           requires="mrcfile"),
    Format("metaimage", MetaImageSource, (".mha", ".mhd"), (), "MetaImage (ITK), through SimpleITK",
           requires="SimpleITK", aliases=("mha", "mhd")),
    Format("inv3", Inv3Source, (".inv3",), (), "InVesalius 3 project"),
    Format("den", DenSource, (".den",), (), "VolPack density file"),
)}


def _lookup(name: str) -> Format:
    key = str(name).lower()
    for fmt in FORMATS.values():
        if key == fmt.name or key in fmt.aliases:
            return fmt
    raise DataError(f"unknown format {name!r} (known: {', '.join(FORMATS)})")


def detect_format(path: str) -> Format:
    """The :class:`Format` of ``path`` from its extension or its folder content.

    ``"file.h5:/inner/path"`` is recognised by the part before the colon.

    Raises
    ------
    DataFileNotFound
        A folder or file with no known extension that does not exist.
    DataError
        Neither the extension nor the content names a known format.
    """
    path = os.fspath(path)
    lower = path.lower().rstrip("/\\")
    ends = sorted(((ext, fmt) for fmt in FORMATS.values() for ext in fmt.extensions),
                  key=lambda e: -len(e[0]))
    for ext, fmt in ends:
        if lower.endswith(ext) or (ext + ":") in lower and not os.path.exists(path):
            if fmt.name == "zarr" and os.path.isdir(path) and is_ome_zarr(path):
                return FORMATS["ome-zarr"]
            return fmt
    if os.path.isdir(path):
        for fmt in FORMATS.values():
            if fmt.folder is not None and fmt.folder(path):
                return fmt
        raise DataError(f"{path}: the folder holds no volume of a known format (Zarr metadata, "
                        "DICOM files or TIFF slices); give format= (--format)")
    if not os.path.exists(path):
        raise DataFileNotFound(f"{path}: file does not exist")
    known = ", ".join(e for e, _ in sorted(ends))
    raise DataError(f"{path}: unknown file type (known extensions: {known}); give format= (--format) "
                    f"one of {', '.join(FORMATS)}")


def open_source(path: str | os.PathLike, format: str | None = None, **options: Any) -> Source:
    """Open a volume file as a :class:`~diaphane.io.base.Source` (headers only).

    Parameters
    ----------
    path : str or path-like
        A file, a folder (Zarr store, DICOM series), or ``"file.h5:/dataset"``.
    format : str, optional
        A name from :data:`FORMATS` (or an alias: ``"nii"``, ``"h5"``, ``"dcm"``);
        found from the path when omitted.
    **options
        Reader options (see :data:`FORMATS`), e.g. ``dims=``, ``dtype=`` for raw,
        ``dataset=`` for HDF5, ``array=`` for Zarr, ``series=`` for DICOM;
        ``spacing=`` and ``origin=`` for every format.

    Returns
    -------
    Source
        Knows ``dims``, ``dtype``, ``spacing``, ``origin``, ``n_steps`` and
        reads any sub-box of any time step with ``read(box, t)``.

    Raises
    ------
    DataFileNotFound, DataError
        Missing file, unknown format or option, or a bad header; the message
        starts with the path.
    """
    path = os.fspath(path)
    fmt = _lookup(format) if format is not None else detect_format(path)
    if options.get("level") in (None, 0) and "level" not in fmt.options:
        options.pop("level", None)  # every format has its full-resolution level 0
    unknown = sorted(set(options) - set(fmt.all_options))
    if unknown:
        raise DataError(f"{path}: format {fmt.name!r} takes no option {', '.join(unknown)} "
                        f"(it takes {', '.join(fmt.all_options)})")
    with library_errors(path, f"{fmt.name} file"):
        return fmt.reader(path, **{k: v for k, v in options.items() if v is not None})


def open_volume(path: str | os.PathLike, format: str | None = None, *, t: int = 0,
                **options: Any) -> Volume:
    """Open time step ``t`` of a volume file as a :class:`~diaphane.volume.Volume`.

    The array is memory-mapped where the format allows (raw, npy, raw-encoded
    NRRD, uncompressed and unscaled NIfTI, den), never copied without need;
    spacing and origin come from the header unless given; ``volume.source``
    is the :class:`~diaphane.io.base.Source`, for reading other steps or bricks.
    A :class:`DataWarning` reports NaN voxels (they are rendered transparent).

    Parameters
    ----------
    path, format, **options
        As for :func:`open_source`.
    t : int
        Time step, default 0.

    Examples
    --------
    >>> vol = open_volume("ct.raw", dims=[512, 512, 300], dtype="int16",
    ...                   spacing=(0.7, 0.7, 1.25))       # doctest: +SKIP
    """
    return open_source(path, format, **options).volume(t)

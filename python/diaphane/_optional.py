"""The optional packages, the extra that brings each one, and the one way to import them.

The wheel needs only numpy; everything else is optional and comes with an extra
(``pip install 'diaphane[io]'``).  :data:`PACKAGES` is the single table of them:
``require`` imports from it with a message naming the extra, ``diaphane doctor``
reports from it, and a test checks it against the wheel's metadata.

>>> from diaphane._optional import require
>>> h5py = require("h5py", "reading HDF5 files")  # doctest: +SKIP
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass
from types import ModuleType

from .errors import MissingDependency


@dataclass(frozen=True)
class Optional:
    """One optional package.

    Attributes
    ----------
    module : str
        Import name (``nrrd``).
    package : str
        Distribution name to install (``pynrrd``).
    extra : str
        The extra of diaphane that brings it (``io``).
    purpose : str
        What it enables, as the subject of a sentence ("reading NRRD files").
    """

    module: str
    package: str
    extra: str
    purpose: str

    @property
    def install(self) -> str:
        return f"pip install 'diaphane[{self.extra}]'"


#: every optional import of the package, by import name
PACKAGES: dict[str, Optional] = {p.module: p for p in (
    Optional("h5py", "h5py", "io", "reading HDF5 files"),
    Optional("hdf5plugin", "hdf5plugin", "io", "reading zstd and blosc chunks of HDF5 files"),
    Optional("zarr", "zarr", "io", "reading Zarr stores"),
    Optional("nibabel", "nibabel", "io", "reading NIfTI files"),
    Optional("nrrd", "pynrrd", "io", "reading NRRD files"),
    Optional("pydicom", "pydicom", "io", "reading DICOM series"),
    Optional("meshio", "meshio", "io", "reading unstructured meshes (.vtu, .vtk, .msh, ...)"),
    Optional("tifffile", "tifffile", "io", "reading TIFF stacks"),
    Optional("mrcfile", "mrcfile", "io", "reading MRC maps"),
    Optional("xarray", "xarray", "io", "reading NetCDF files"),
    Optional("netCDF4", "netcdf4", "io", "reading NetCDF files"),
    Optional("SimpleITK", "simpleitk", "itk", "reading MetaImage files"),
    Optional("mpi4py", "mpi4py", "mpi", "running under mpiexec"),
    Optional("aiohttp", "aiohttp", "serve", "serving the browser viewer"),
    Optional("simplejpeg", "simplejpeg", "serve", "sending JPEG frames to the viewer"),
    Optional("lz4", "lz4", "serve", "lz4 compression of frames and compositing messages"),
    Optional("zstandard", "zstandard", "serve", "zstd compression of frames and compositing messages"),
    Optional("imageio_ffmpeg", "imageio-ffmpeg", "video", "writing video files"),
    Optional("ipykernel", "ipykernel", "jupyter", "running diaphane.Viewer in a notebook kernel"),
    Optional("simgrid", "simgrid", "sim", "simulating the drivers on a cluster (diaphane simulate)"),
)}

#: what each extra is for (README and ``diaphane doctor`` say the same); ``all`` is
#: every extra here.  The ``sim`` extra (simgrid, built from source for many minutes) is
#: in :data:`SOURCE_EXTRAS` instead and stays out of ``all``.
EXTRAS: dict[str, str] = {
    "io": "readers for HDF5, Zarr and OME-Zarr, NIfTI, NRRD, DICOM, TIFF, MRC and NetCDF",
    "itk": "the MetaImage (.mha, .mhd) reader, through SimpleITK",
    "mpi": "mpi4py and the MPICH wheel, which puts mpiexec next to the interpreter",
    "serve": "the browser viewer's server and relay (aiohttp), its JPEG encoder (simplejpeg) and the lz4 and "
             "zstd compressors (lz4, zstandard)",
    "video": "animate to .mp4 and other video files (imageio-ffmpeg, which ships ffmpeg)",
    "jupyter": "diaphane.Viewer in a notebook cell: the serve extra and a notebook kernel (ipykernel)",
}

#: extras whose packages build from source (not in ``all``)
SOURCE_EXTRAS: dict[str, str] = {
    "sim": "the cluster simulator (diaphane simulate) through SimGrid, which builds from source",
}


#: extras that bring another extra's packages too (``jupyter``: the viewer's server)
INCLUDES: dict[str, tuple[str, ...]] = {"jupyter": ("serve",)}


def installed(module: str) -> bool:
    """Whether ``module`` can be found (it may still fail to import)."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def require(module: str, what: str | None = None) -> ModuleType:
    """Import ``module`` (an entry of :data:`PACKAGES`, or a submodule of one).

    Parameters
    ----------
    module : str
        Import name, e.g. ``"h5py"`` or ``"aiohttp.web"``.
    what : str, optional
        What the caller is doing, for the message (default: the table's purpose).

    Raises
    ------
    MissingDependency
        The package is not installed (the message names the extra and the
        package), or it is installed but fails to import (the message says why).
    """
    root = module.partition(".")[0]
    entry = PACKAGES[root]
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        doing = what or entry.purpose
        if not installed(root):
            raise MissingDependency(f"{doing} needs the '{entry.package}' package: {entry.install} "
                                    f"(or pip install {entry.package})") from exc
        raise MissingDependency(f"{doing}: '{entry.package}' is installed but does not import ({exc}); "
                                f"reinstall it with {entry.install}") from exc

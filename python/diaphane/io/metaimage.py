"""MetaImage (``.mha``, ``.mhd`` + data file), through SimpleITK (the ``itk`` extra).

The header is read first (``ReadImageInformation``: size, pixel type,
spacing, origin, direction); ITK's world is LPS, converted to RAS+ like DICOM
and NRRD (shared/DESIGN.md §6).  A box is read with the reader's extraction
region, which MetaIO streams from the file, so only the slices of the box are
read.  Vector (multi-component) pixels and images that are not 3D are refused.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from ..errors import DataError
from ..model.orientation import lps_to_ras
from ._common import ReaderSource, check_dims, check_dtype, need, require_file

EXTENSIONS = (".mha", ".mhd")


def _reader(path: str):
    sitk = need("SimpleITK", "MetaImage")
    r = sitk.ImageFileReader()
    r.SetFileName(path)
    r.SetImageIO("MetaImageIO")
    return r


class MetaImageSource(ReaderSource):
    """A MetaImage volume.

    Parameters
    ----------
    path : str
        ``.mha`` (header and data in one file) or ``.mhd`` (header naming a data file).
    spacing, origin : (x, y, z), optional
        Override the header.
    """

    format = "metaimage"

    def __init__(self, path: str, *, spacing: Any = None, origin: Any = None) -> None:
        sitk = need("SimpleITK", "MetaImage")
        path = os.fspath(path)
        require_file(path)
        r = _reader(path)
        try:
            r.ReadImageInformation()
        except RuntimeError as exc:
            raise DataError(f"{path}: not a readable MetaImage header: {_first_line(exc)}") from None
        if r.GetDimension() != 3:
            raise DataError(f"{path}: wrong number of dims: expected a 3D image, got {r.GetDimension()}D "
                            f"(size {list(r.GetSize())})")
        if r.GetNumberOfComponents() != 1:
            raise DataError(f"{path}: unsupported dtype: {r.GetNumberOfComponents()} components per pixel; "
                            "only scalar images")
        try:
            dt = np.dtype(sitk.GetArrayViewFromImage(sitk.Image([1, 1, 1], r.GetPixelID())).dtype)
        except (RuntimeError, TypeError) as exc:
            raise DataError(f"{path}: unsupported pixel type {sitk.GetPixelIDValueAsString(r.GetPixelID())!r}: {exc}") from None
        check_dtype(path, dt)
        dims, _ = check_dims(path, list(r.GetSize()))
        sp = list(r.GetSpacing())
        d = np.asarray(r.GetDirection(), np.float64).reshape(3, 3)
        axes, org = lps_to_ras(d * np.asarray(sp)[None, :], r.GetOrigin())
        super().__init__(path, dims, dt, sp, org, 1, spacing_override=spacing, origin_override=origin,
                         axes=axes, info={"pixel_type": sitk.GetPixelIDValueAsString(r.GetPixelID())})
        self._check_data_size(path, r, dims, dt)
        #: voxels fetched by reads (for tests: a box reads only its region)
        self.fetched = 0

    @staticmethod
    def _check_data_size(path: str, r, dims, dt) -> None:
        """A raw (uncompressed) data file must hold exactly the voxels of the header."""
        header = {}
        try:
            with open(path, "rb") as f:
                for raw in f:
                    line = raw.decode("latin-1").strip()
                    key, _, value = line.partition("=")
                    header[key.strip()] = value.strip()
                    if key.strip() == "ElementDataFile":
                        break
        except OSError as exc:
            raise DataError(f"{path}: cannot read the header: {exc}") from None
        if header.get("CompressedData", "False").lower() == "true":
            return
        name = header.get("ElementDataFile", "")
        data_path = path if name == "LOCAL" else os.path.join(os.path.dirname(path), name)
        if name != "LOCAL" and not os.path.isfile(data_path):
            raise DataError(f"{path}: the data file {name!r} it names does not exist")
        need_bytes = int(np.prod(dims)) * dt.itemsize
        size = os.path.getsize(data_path)
        if name == "LOCAL":
            with open(path, "rb") as f:
                for raw in f:
                    if raw.decode("latin-1").strip().startswith("ElementDataFile"):
                        break
                start = f.tell()
            size -= start
        if size < need_bytes:
            raise DataError(f"{path}: file size does not match the header (too short): the data have {size} "
                            f"bytes but the size {list(dims)} x {dt.name} needs {need_bytes}")

    def _read(self, box, t):
        sitk = need("SimpleITK", "MetaImage")
        (x0, x1), (y0, y1), (z0, z1) = box
        r = _reader(self.path)
        r.SetExtractIndex([x0, y0, z0])
        r.SetExtractSize([x1 - x0, y1 - y0, z1 - z0])
        try:
            img = r.Execute()
        except RuntimeError as exc:
            raise DataError(f"{self.path}: cannot read the data: {_first_line(exc)}") from None
        out = sitk.GetArrayFromImage(img)
        self.fetched += out.size
        return out.astype(self.dtype, copy=False)


def _first_line(exc: Exception) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    for ln in lines:
        if "Description" in ln or "error" in ln.lower():
            return ln
    return lines[-1] if lines else type(exc).__name__

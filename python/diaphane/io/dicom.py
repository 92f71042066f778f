"""A folder of DICOM slices of one series, through pydicom.

Slices are sorted by their ``ImagePositionPatient`` projected on the slice
normal (the cross product of the two ``ImageOrientationPatient`` directions).
Spacing is ``PixelSpacing`` in-plane (``[row, column]`` spacing, i.e. y then
x) and the difference of the sorted positions across slices (never
``SliceThickness``); slice positions that are not evenly spaced are an error.
The origin is the position of the first slice and the orientation the two
``ImageOrientationPatient`` directions and the step between slice
positions, converted from DICOM's LPS to RAS+ (shared/DESIGN.md §6); a
gantry tilt (slices not stacked along their normal) is refused as shear.
The modality is the ``Modality`` tag.

``RescaleSlope`` / ``RescaleIntercept`` are applied: the result is int16 when
every slope is 1, every intercept an integer and the stored range
(``BitsStored``) shifted by it fits int16; float32 otherwise; the stored type
when there is no rescaling.

Headers are read when the source is opened (pixel data are not); a box read
opens only the slices in its z range.  Files that are not DICOM, and DICOM
files without pixel data (DICOMDIR, reports), are skipped.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from ..errors import DataError
from ..model.orientation import lps_to_ras
from ._common import ReaderSource, check_file_size, need, require_dir

INT16 = (-(2**15), 2**15 - 1)


def _float(ds, key: str, default: float) -> float:
    v = ds.get(key)
    return default if v is None or v == "" else float(v)


def _stored_dtype(path: str, ds) -> np.dtype:
    bits, signed = int(ds.get("BitsAllocated", 0)), int(ds.get("PixelRepresentation", 0))
    if int(ds.get("SamplesPerPixel", 1)) != 1:
        raise DataError(f"{path}: unsupported dtype: {ds.SamplesPerPixel} samples per pixel "
                        f"({ds.get('PhotometricInterpretation', '?')}); only grey-scale images")
    if bits not in (8, 16, 32):
        raise DataError(f"{path}: unsupported dtype: BitsAllocated {bits} (8, 16 or 32 are "
                        "read)")
    return np.dtype(f"{'i' if signed else 'u'}{bits // 8}")


def _series_label(uid: str, slices: list) -> str:
    ds = slices[0][1]
    return (f"{uid} (SeriesNumber {ds.get('SeriesNumber', '?')}, "
            f"{str(ds.get('SeriesDescription', '')) or 'no description'!r}, {len(slices)} files)")


class DicomSource(ReaderSource):
    """One DICOM series from a folder of slice files.

    Parameters
    ----------
    path : str
        The folder, or one of its files (then that file's series is read).
    series : str or int, optional
        ``SeriesInstanceUID`` or ``SeriesNumber`` of the series to read when
        the folder holds several.
    spacing, origin : (x, y, z), optional
        Override the values from the headers.

    Raises
    ------
    DataFileNotFound
        The folder does not exist.
    DataError
        No DICOM images, several series and none chosen, unevenly spaced or
        duplicate slice positions, slices that differ in size, unsupported
        pixel formats, a single slice, or pixel data of the wrong length.
    """

    format = "dicom"

    def __init__(self, path: str, *, series: Any = None, spacing: Any = None,
                 origin: Any = None) -> None:
        pydicom = need("pydicom", "DICOM")
        path = os.fspath(path)
        folder = path
        if os.path.isfile(path):
            folder = os.path.dirname(path) or "."
            if series is None:
                try:
                    series = str(pydicom.dcmread(path, stop_before_pixels=True)
                                 .get("SeriesInstanceUID", ""))
                except (pydicom.errors.InvalidDicomError, EOFError, OSError, ValueError) as exc:
                    raise DataError(f"{path}: not a readable DICOM file: {exc}") from None
        require_dir(folder, "DICOM folder")
        by_series: dict[str, list] = {}
        for name in sorted(os.listdir(folder)):
            full = os.path.join(folder, name)
            if not os.path.isfile(full):
                continue
            try:
                ds = pydicom.dcmread(full, defer_size=256)
            except (pydicom.errors.InvalidDicomError, EOFError, OSError, ValueError):
                continue
            if "PixelData" not in ds:
                continue
            by_series.setdefault(str(ds.get("SeriesInstanceUID", "")), []).append((full, ds))
        if not by_series:
            raise DataError(f"{folder}: no DICOM image files in the folder")
        slices = self._choose(folder, by_series, series)
        first_path, first = slices[0]
        if int(first.get("NumberOfFrames", 1) or 1) > 1:
            raise DataError(f"{first_path}: multi-frame (enhanced) DICOM is not supported")
        stored = _stored_dtype(first_path, first)
        rows, cols = int(first.get("Rows", 0)), int(first.get("Columns", 0))
        if rows < 1 or cols < 1:
            raise DataError(f"{first_path}: zero dims: Rows {rows}, Columns {cols}")
        if len(slices) < 2:
            raise DataError(f"{first_path}: wrong number of dims: the series has a single slice "
                            f"({cols} x {rows}), a 2D image; a volume needs at least 2 slices")
        iop = np.asarray(first.get("ImageOrientationPatient", [1, 0, 0, 0, 1, 0]), dtype=float)
        row_dir, col_dir = iop[:3], iop[3:]
        normal = np.cross(row_dir, col_dir)
        pixel = [float(v) for v in first.get("PixelSpacing", [1.0, 1.0])]
        positions = []
        for file, ds in slices:
            if (int(ds.get("Rows", 0)), int(ds.get("Columns", 0))) != (rows, cols):
                raise DataError(f"{file}: slice size {ds.Columns} x {ds.Rows} differs from "
                                f"{cols} x {rows} of {first_path}")
            if _stored_dtype(file, ds) != stored:
                raise DataError(f"{file}: pixel format differs from that of {first_path}")
            other = np.asarray(ds.get("ImageOrientationPatient", iop), dtype=float)
            if not np.allclose(other, iop, atol=1e-4):
                raise DataError(f"{file}: ImageOrientationPatient {other.tolist()} differs from "
                                f"{iop.tolist()} of {first_path}")
            if "ImagePositionPatient" not in ds:
                raise DataError(f"{file}: no ImagePositionPatient, the slices cannot be sorted")
            positions.append(float(np.dot(np.asarray(ds.ImagePositionPatient, float), normal)))
            self._check_pixel_length(file, ds, rows * cols * stored.itemsize)
        order = np.argsort(positions, kind="stable")
        pos = np.asarray(positions)[order]
        gaps = np.diff(pos)
        dz = float(np.mean(gaps))
        if gaps.min() <= 1e-6 * max(1.0, abs(dz)):
            k = int(np.argmin(gaps))
            raise DataError(f"{folder}: two slices at the same position {pos[k]:g} "
                            f"({slices[order[k]][0]}, {slices[order[k + 1]][0]}); "
                            "several volumes in one series are not supported")
        if np.ptp(gaps) > 1e-3 * dz + 1e-4:
            raise DataError(f"{folder}: slice spacing is not uniform: gaps between sorted slice "
                            f"positions range from {gaps.min():g} to {gaps.max():g} "
                            f"(positions {np.round(pos, 4).tolist()})")
        self._files = [slices[i][0] for i in order]
        self._rescale = [(_float(slices[i][1], "RescaleSlope", 1.0),
                          _float(slices[i][1], "RescaleIntercept", 0.0)) for i in order]
        out_dt = self._output_dtype(first, stored)
        sp = (pixel[1], pixel[0], dz)
        org = np.asarray(slices[order[0]][1].ImagePositionPatient, float)
        last = np.asarray(slices[order[-1]][1].ImagePositionPatient, float)
        axes = np.column_stack([row_dir * sp[0], col_dir * sp[1], (last - org) / (len(slices) - 1)])
        if not (np.all(np.isfinite(axes)) and np.all(np.isfinite(org))):
            raise DataError(f"{first_path}: ImageOrientationPatient or ImagePositionPatient is not finite")
        axes, org = lps_to_ras(axes, org)
        super().__init__(folder, (cols, rows, len(slices)), out_dt, sp, org, 1,
                         spacing_override=spacing, origin_override=origin, axes=axes,
                         info={"series": str(first.get("SeriesInstanceUID", "")),
                               "modality": str(first.get("Modality", "")),
                               "stored_dtype": str(stored)},
                         modality=str(first.get("Modality", "")).upper() or None)

    @staticmethod
    def _choose(folder: str, by_series: dict, series: Any) -> list:
        if series is None:
            if len(by_series) == 1:
                return next(iter(by_series.values()))
            labels = "; ".join(_series_label(uid, s) for uid, s in sorted(by_series.items()))
            raise DataError(f"{folder}: {len(by_series)} DICOM series in one folder, choose one "
                            f"with series= (a SeriesInstanceUID or SeriesNumber): {labels}")
        for uid, s in by_series.items():
            if str(series) in (uid, str(s[0][1].get("SeriesNumber", ""))):
                return s
        labels = "; ".join(_series_label(uid, s) for uid, s in sorted(by_series.items()))
        raise DataError(f"{folder}: no DICOM series {series!r} in the folder: {labels}")

    @staticmethod
    def _check_pixel_length(file: str, ds, expected: int) -> None:
        ts = getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None)
        if ts is not None and ts.is_compressed:
            return
        elem = ds.get_item("PixelData")
        length = getattr(elem, "length", None)
        if length is None:
            length = len(elem.value)
        if length in (expected, expected + 1):  # one byte pads odd lengths
            return
        check_file_size(file, length, expected, "Rows x Columns x BitsAllocated",
                        noun="the pixel data")

    def _output_dtype(self, ds, stored: np.dtype) -> np.dtype:
        if all(r == (1.0, 0.0) for r in self._rescale):
            return stored
        bits = int(ds.get("BitsStored", stored.itemsize * 8))
        lo, hi = ((-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if stored.kind == "i"
                  else (0, 2**bits - 1))
        if all(s == 1.0 and float(b).is_integer() and INT16[0] <= lo + b and hi + b <= INT16[1]
               for s, b in self._rescale):
            return np.dtype(np.int16)
        return np.dtype(np.float32)

    def _read(self, box, t):
        pydicom = need("pydicom", "DICOM")
        (x0, x1), (y0, y1), (z0, z1) = box
        out = np.empty((z1 - z0, y1 - y0, x1 - x0), self.dtype)
        for k in range(z0, z1):
            file = self._files[k]
            try:
                px = pydicom.dcmread(file).pixel_array[y0:y1, x0:x1]
            except Exception as exc:  # missing decoders, corrupt data
                raise DataError(f"{file}: cannot decode the pixel data: {exc}") from None
            slope, inter = self._rescale[k]
            if self.dtype.kind == "f":
                out[k - z0] = px.astype(np.float64) * slope + inter
            elif (slope, inter) != (1.0, 0.0):
                out[k - z0] = px.astype(np.int32) + int(inter)
            else:
                out[k - z0] = px
        return out

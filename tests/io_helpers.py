"""Writers of small test files for tests/test_io.py (nothing binary is committed).

Each writer produces a file the way the format's own tools would, from an
array indexed ``[z, y, x]`` (or ``[t, z, y, x]``), and takes keyword arguments
that break one thing at a time for the failure tests.
"""

from __future__ import annotations

import gzip
import io
import json
import mmap
import os
import plistlib
import struct
import tarfile
from pathlib import Path

import numpy as np

#: a small anisotropic grid with a non-zero origin and non-cubic dims
SHAPE = (5, 6, 7)            # (nz, ny, nx)
DIMS = (7, 6, 5)             # (nx, ny, nz)
SPACING = (0.5, 0.75, 2.0)   # (x, y, z)
ORIGIN = (-3.0, 4.5, 10.0)
BOX = ((2, 6), (1, 4), (1, 5))   # ((x0, x1), (y0, y1), (z0, z1))


def ramp(shape=SHAPE, dtype=np.uint16, steps: int | None = None) -> np.ndarray:
    """``a[z, y, x] = x + 10 y + 100 z`` (+ 1000 t): any axis mix-up shows."""
    dtype = np.dtype(dtype)
    z, y, x = np.indices(shape)
    a = x + 10 * y + 100 * z
    if steps is not None:
        a = np.stack([a + 1000 * t for t in range(steps)])
    if dtype.kind == "u" and dtype.itemsize == 1:
        a = a % 251
    return a.astype(dtype)


def sub(a: np.ndarray, box=BOX) -> np.ndarray:
    (x0, x1), (y0, y1), (z0, z1) = box
    return a[..., z0:z1, y0:y1, x0:x1]


def backed_by_mmap(a: np.ndarray) -> bool:
    """Whether ``a`` is a view of a memory map (walks the ``.base`` chain)."""
    while a is not None:
        if isinstance(a, mmap.mmap):
            return True
        a = getattr(a, "base", None)
    return False


# -- raw / npy ---------------------------------------------------------------

def write_raw(path, a, *, sidecar: dict | None = None, byte_order: str = "little",
              offset: int = 0, extra: bytes = b"", truncate: int = 0) -> str:
    """Write ``a`` raw (x fastest) with ``offset`` junk bytes before and a sidecar."""
    path = str(path)
    order = "<" if byte_order == "little" else ">"
    data = a.astype(a.dtype.newbyteorder(order)).tobytes()
    with open(path, "wb") as f:
        f.write(b"\xab" * offset + data[:len(data) - truncate] + extra)
    if sidecar is not False:
        meta = {"dims": list(a.shape[::-1] if a.ndim == 3 else a.shape[1:][::-1] + (a.shape[0],)),
                "dtype": a.dtype.name, "byte_order": byte_order}
        if offset:
            meta["offset"] = offset
        meta.update(sidecar or {})
        with open(os.path.splitext(path)[0] + ".json", "w") as f:
            json.dump(meta, f)
    return path


def write_npy_header(path, shape, descr: str = "<u2", data: bytes = b"", fortran=False) -> str:
    """An ``.npy`` file with a hand-made header (claims anything) and ``data`` after it."""
    path = str(path)
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(
            f, {"descr": descr, "fortran_order": fortran, "shape": tuple(shape)})
        f.write(data)
    return path


# -- NRRD ----------------------------------------------------------------------

def write_nrrd(path, a, *, spacing=SPACING, origin=ORIGIN, encoding: str = "raw",
               endian: str = "little", detached: bool = False, fields: dict | None = None,
               data: bytes | None = None, directions: str | None = None) -> str:
    """A NRRD file written by hand from the spec (fastest axis first).

    ``fields`` overrides or adds header fields (value None removes one);
    ``data`` replaces the encoded payload.
    """
    path = str(path)
    ntype = {"u1": "uint8", "i1": "int8", "u2": "uint16", "i2": "int16", "u4": "uint32",
             "i4": "int32", "f4": "float", "f8": "double"}[a.dtype.str[1:]]
    sizes = list(a.shape[::-1])
    sx, sy, sz = spacing
    dirs = directions or f"({sx},0,0) (0,{sy},0) (0,0,{sz})"
    head = {"type": ntype, "dimension": str(a.ndim), "space": "right-anterior-superior",
            "sizes": " ".join(map(str, sizes)), "space directions": dirs + (" none" if a.ndim == 4 else ""),
            "kinds": "domain domain domain" + (" time" if a.ndim == 4 else ""),
            "endian": endian, "encoding": encoding,
            "space origin": "({},{},{})".format(*origin)}
    order = "<" if endian == "little" else ">"
    payload = a.astype(a.dtype.newbyteorder(order)).tobytes()
    if encoding == "gzip":
        payload = gzip.compress(payload)
    elif encoding == "ascii":
        payload = " ".join(str(v) for v in a.ravel()).encode() + b"\n"
    if data is not None:
        payload = data
    data_path = None
    if detached:
        data_path = os.path.splitext(path)[0] + (".raw.gz" if encoding == "gzip" else ".raw")
        head["data file"] = os.path.basename(data_path)
    for k, v in (fields or {}).items():
        if v is None:
            head.pop(k, None)
        else:
            head[k] = v
    text = "NRRD0004\n# written by tests/io_helpers.py\n" + "".join(
        f"{k}: {v}\n" for k, v in head.items()) + "\n"
    with open(path, "wb") as f:
        f.write(text.encode())
        if not detached:
            f.write(payload)
    if detached:
        with open(data_path, "wb") as f:
            f.write(payload)
    return path


# -- NIfTI -----------------------------------------------------------------------

def write_nifti(path, a, *, spacing=SPACING, origin=ORIGIN, affine=None, dtype=None) -> str:
    """Save ``a`` ([z, y, x] or [t, z, y, x]) with nibabel, which indexes (x, y, z[, t])."""
    import nibabel as nib
    xyz = a.transpose(2, 1, 0) if a.ndim == 3 else a.transpose(3, 2, 1, 0)
    if affine is None:
        affine = np.diag([*spacing, 1.0])
        affine[:3, 3] = origin
    img = nib.Nifti1Image(np.asarray(xyz), affine)
    if dtype is not None:
        img.set_data_dtype(dtype)
    img.header.set_xyzt_units("mm", "sec")
    nib.save(img, str(path))
    return str(path)


def patch_nifti(path, **fields) -> str:
    """Change header fields of a saved NIfTI (e.g. ``scl_slope=2.0``, ``dim=[...]``)."""
    import nibabel as nib
    path = str(path)
    gz = path.endswith(".gz")
    raw = gzip.decompress(Path(path).read_bytes()) if gz else Path(path).read_bytes()
    hdr = nib.Nifti1Header.from_fileobj(io.BytesIO(raw))
    for k, v in fields.items():
        hdr[k] = v
    raw = hdr.binaryblock + raw[len(hdr.binaryblock):]
    with open(path, "wb") as f:
        f.write(gzip.compress(raw) if gz else raw)
    return path


def write_nifti_header(path, shape, dtype=np.int16, data: bytes = b"") -> str:
    """A NIfTI file whose header claims ``shape`` (x, y, z[, t]), followed by ``data``."""
    import nibabel as nib
    path = str(path)
    hdr = nib.Nifti1Header()
    hdr.set_data_dtype(dtype)
    dim = np.ones(8, dtype=np.int16)
    dim[0] = len(shape)
    dim[1:1 + len(shape)] = shape
    hdr["dim"] = dim
    hdr["pixdim"] = [1, 1, 1, 1, 1, 1, 1, 1]
    hdr["vox_offset"] = 352
    raw = hdr.binaryblock + b"\0" * 4 + data
    with open(path, "wb") as f:
        f.write(gzip.compress(raw) if path.endswith(".gz") else raw)
    return path


# -- DICOM -------------------------------------------------------------------------

def write_dicom_series(folder, stored, *, spacing=SPACING, origin=ORIGIN, slope=None,
                       intercept=None, series_uid=None, series_number=1, description="test",
                       positions=None, orientation=(1, 0, 0, 0, 1, 0), bits_stored=None,
                       prefix="slice", shuffle=True, edit=None) -> list[str]:
    """Write one CT slice file per z of ``stored`` (the stored pixel values).

    Slices go along the orientation's normal from ``origin`` every ``spacing[2]``
    unless ``positions`` gives each slice's ImagePositionPatient; file names and
    InstanceNumbers are shuffled so that only the positions can sort them.
    ``edit(k, ds)`` may change slice ``k`` before it is saved.
    """
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, generate_uid
    os.makedirs(folder, exist_ok=True)
    series_uid = series_uid or generate_uid()
    iop = np.asarray(orientation, float)
    normal = np.cross(iop[:3], iop[3:])
    nz, ny, nx = stored.shape
    order = np.random.default_rng(7).permutation(nz) if shuffle else np.arange(nz)
    files = []
    for k in range(nz):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = CTImageStorage
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = Dataset()
        ds.file_meta = meta
        ds.SOPClassUID, ds.SOPInstanceUID = CTImageStorage, meta.MediaStorageSOPInstanceUID
        ds.Modality, ds.SeriesInstanceUID = "CT", series_uid
        ds.SeriesNumber, ds.SeriesDescription = series_number, description
        ds.InstanceNumber = int(nz - k)
        ds.Rows, ds.Columns = ny, nx
        bits = stored.dtype.itemsize * 8
        ds.BitsAllocated, ds.BitsStored = bits, bits_stored or bits
        ds.HighBit = ds.BitsStored - 1
        ds.PixelRepresentation = 1 if stored.dtype.kind == "i" else 0
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
        ds.PixelSpacing = [spacing[1], spacing[0]]
        ds.ImageOrientationPatient = [float(v) for v in iop]
        pos = positions[k] if positions is not None else np.asarray(origin) + k * spacing[2] * normal
        ds.ImagePositionPatient = [float(v) for v in pos]
        ds.SliceThickness = 99.0  # must not be used
        if slope is not None:
            ds.RescaleSlope = slope
        if intercept is not None:
            ds.RescaleIntercept = intercept
        ds.PixelData = stored[k].astype(stored.dtype.newbyteorder("<")).tobytes()
        if edit is not None:
            edit(k, ds)
        name = os.path.join(str(folder), f"{prefix}{order[k]:03d}.dcm")
        try:
            ds.save_as(name, enforce_file_format=True)        # pydicom >= 3
        except TypeError:
            ds.save_as(name, write_like_original=False)       # pydicom 2
        files.append(name)
    return files


# -- InVesalius, VolPack -------------------------------------------------------------

def write_inv3(path, a, *, spacing=SPACING, dtype=None, shape=None, data: bytes | None = None) -> str:
    """An InVesalius project: gzip tar of tmpXXXX/main.plist and tmpXXXX/matrix.dat."""
    path = str(path)
    main = {"format_version": 1, "modality": "CT", "name": "test",
            "matrix": {"dtype": dtype or a.dtype.name, "filename": "matrix.dat",
                       "shape": list(shape if shape is not None else a.shape)},
            "spacing": list(spacing), "orientation": 1}
    blobs = {"tmpabc123/main.plist": plistlib.dumps(main),
             "tmpabc123/matrix.dat": data if data is not None else
             a.astype(a.dtype.newbyteorder("<")).tobytes()}
    with tarfile.open(path, "w:gz") as tar:
        for name, blob in blobs.items():
            info = tarfile.TarInfo(name)
            info.size = len(blob)
            tar.addfile(info, io.BytesIO(blob))
    return path


def write_den(path, a, *, byte_order: str = "little", sizes=None, count=None, version=1,
              extra: bytes = b"", truncate: int = 0) -> str:
    """A VolPack .den file: 29 int16 + 1 int32 header, then uint8 voxels x fastest."""
    path = str(path)
    nz, ny, nx = a.shape
    lx, ly, lz = sizes if sizes is not None else (nx, ny, nz)
    n = count if count is not None else lx * ly * lz
    order = "<" if byte_order == "little" else ">"
    shorts = [version] + [0, 0, 0] + [lx - 1, ly - 1, lz - 1] + [lx, ly, lz]
    shorts += [0, 0, 0] + [lx - 1, ly - 1, lz - 1] + [lx, ly, lz]
    shorts += [0, 0, 0] + [lx - 1, ly - 1, lz - 1] + [lx, ly, lz] + [0]
    head = struct.pack(order + "29hi", *[int(np.int16(s)) if -32768 <= s <= 32767 else 0
                                         for s in shorts], n)
    body = a.astype(np.uint8).tobytes()
    with open(path, "wb") as f:
        f.write(head + body[:len(body) - truncate] + extra)
    return path

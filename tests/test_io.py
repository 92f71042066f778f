"""Tests of diaphane.io: every reader, the dispatch, and the failure messages.

All files are generated in ``tmp_path`` (tests/io_helpers.py); the real volumes
of shared/DATA.md are used when they are installed and skipped otherwise.

Failure kinds tested per reader ("n/a" says why a kind does not apply):

=======  =======  ========  =====  ==========  ======  =====  ====  ======
reader   missing  size      dtype  zero/neg    absurd  ndims  NaN   memory
=======  =======  ========  =====  ==========  ======  =====  ====  ======
raw      yes      yes       yes    yes         yes     yes    yes   n/a (mapped)
npy      yes      yes       yes    yes         yes     yes    yes   n/a (mapped)
nrrd     yes      yes       yes    yes         yes     yes    yes   yes (gzip)
nifti    yes      yes       yes    yes         yes     yes    yes   yes (.gz)
hdf5     yes      corrupt¹  yes    yes         yes²    yes    yes   yes²
zarr     yes      corrupt¹  yes    yes         yes²    yes    yes   yes²
dicom    yes      yes       yes    yes         n/a³    yes⁴   n/a⁵  n/a
inv3     yes      yes       yes    yes         yes     yes    yes   yes
den      yes      yes       n/a⁶   yes         yes     n/a⁷   n/a⁶  n/a (mapped)
=======  =======  ========  =====  ==========  ======  =====  ====  ======

¹ the library keeps sizes consistent; a file that is not HDF5/Zarr is tested.
² a huge sparse dataset is legal: bricks read, the whole volume is refused.
³ Rows/Columns are 16-bit. ⁴ a single slice. ⁵ integer pixels.
⁶ uint8 only. ⁷ the header always has 3 sizes.
"""

from __future__ import annotations

import importlib.util
import inspect
import os
import pickle
import re
import warnings
from pathlib import Path

import numpy as np
import pytest

from diaphane.errors import DataError, DataFileNotFound
from diaphane.io import (FORMATS, DataWarning, Source, detect_format, open_source,
                         open_volume)
from diaphane.io import _common
from diaphane.model.volume import Volume
from io_helpers import (BOX, DIMS, ORIGIN, SHAPE, SPACING, backed_by_mmap, ramp, sub,
                        write_den, write_dicom_series, write_inv3, write_nifti,
                        write_nifti_header, write_npy_header, write_nrrd, write_raw,
                        patch_nifti)


# -- helpers -------------------------------------------------------------------

def check_claims(excinfo, nbytes):
    """The message quotes the header's claim: a byte count of at least ``nbytes``."""
    numbers = [int(n) for n in re.findall(r"\d+", str(excinfo.value))]
    assert max(numbers) >= nbytes, str(excinfo.value)


def check_error(excinfo, path, *words):
    """The message starts with ``path`` and names the problem (case-insensitive words)."""
    msg = str(excinfo.value)
    assert msg.startswith(str(path)), msg
    for w in words:
        assert str(w).lower() in msg.lower(), f"{w!r} not in {msg!r}"


def check_volume(vol, a, spacing=SPACING, origin=ORIGIN):
    """Array, dims, spacing, origin and layout (x fastest) of an opened volume."""
    assert isinstance(vol, Volume)
    assert isinstance(vol.source, Source)
    assert vol.dims == a.shape[::-1]
    assert vol.dtype == a.dtype
    np.testing.assert_array_equal(vol.array, a)
    assert vol.spacing == pytest.approx(spacing)
    assert vol.origin == pytest.approx(origin)
    assert vol.array.flags.c_contiguous            # x fastest
    assert vol.array[0, 0, 1] == a[0, 0, 1]


def check_boxes(src, a):
    """Sub-box reads equal slicing the full array, for every time step."""
    steps = a if a.ndim == 4 else a[np.newaxis]
    nx, ny, nz = src.dims
    for t, step in enumerate(steps):
        for box in (BOX, ((0, nx), (0, ny), (0, nz)), ((nx - 1, nx), (0, 1), (nz - 1, nz))):
            got = src.read(box, t)
            assert got.dtype == src.dtype and got.dtype.isnative
            np.testing.assert_array_equal(got, sub(step, box))


def nan_volume(dtype=np.float32, n=3):
    a = ramp(dtype=dtype)
    a.flat[[5, 17, 99][:n]] = np.nan
    return a


def check_nan_warning(path, **options):
    with pytest.warns(DataWarning) as rec:
        vol = open_volume(path, **options)
    msgs = [str(r.message) for r in rec if "NaN" in str(r.message)]
    assert len(msgs) == 1, msgs
    assert msgs[0].startswith(str(path)) and "3 of 210 voxels are NaN" in msgs[0], msgs[0]
    assert np.isnan(vol.array).sum() == 3


def small_memory(monkeypatch, nbytes=1000):
    monkeypatch.setattr(_common, "physical_memory", lambda: nbytes)


def need(module):
    return pytest.importorskip(module, reason=f"the optional package {module} is not installed")


# -- round trips, every reader -----------------------------------------------------------

def _raw(tmp, a):
    return write_raw(tmp / "v.raw", a, sidecar={"spacing": SPACING, "origin": ORIGIN}), {}, True


def _npy(tmp, a):
    np.save(tmp / "v.npy", a)
    (tmp / "v.json").write_text(f'{{"spacing": {list(SPACING)}, "origin": {list(ORIGIN)}}}')
    return str(tmp / "v.npy"), {}, True


def _nrrd(tmp, a):
    need("nrrd")
    return write_nrrd(tmp / "v.nrrd", a), {}, True


def _nhdr(tmp, a):
    need("nrrd")
    return write_nrrd(tmp / "v.nhdr", a, detached=True), {}, True


def _nrrd_gz(tmp, a):
    need("nrrd")
    return write_nrrd(tmp / "v.nrrd", a, encoding="gzip"), {}, False


def _nrrd_ascii(tmp, a):
    need("nrrd")
    return write_nrrd(tmp / "v.nrrd", a, encoding="ascii"), {}, False


def _nii(tmp, a):
    need("nibabel")
    return write_nifti(tmp / "v.nii", a), {}, True


def _nii_gz(tmp, a):
    need("nibabel")
    return write_nifti(tmp / "v.nii.gz", a), {}, False


def _h5(tmp, a):
    h5py = need("h5py")
    with h5py.File(tmp / "v.h5", "w") as f:
        ds = f.create_dataset("scan/volume", data=a, chunks=(2, 3, 4), compression="gzip")
        ds.attrs["spacing"], ds.attrs["origin"] = SPACING, ORIGIN
        f.create_dataset("scan/thumbnail", data=np.zeros((4, 4)))
    return str(tmp / "v.h5"), {}, False


def _zarr3(tmp, a):
    zarr = need("zarr")
    z = zarr.create_array(str(tmp / "v.zarr"), shape=a.shape, chunks=(2, 3, 4), dtype=a.dtype)
    z[...] = a
    z.attrs.update(spacing=list(SPACING), origin=list(ORIGIN))
    return str(tmp / "v.zarr"), {}, False


def _zarr2_group(tmp, a):
    zarr = need("zarr")
    g = zarr.open_group(str(tmp / "g.zarr"), mode="w", zarr_format=2)
    z = g.create_array("level/0", shape=a.shape, chunks=(3, 3, 3),
                       dtype=a.dtype.newbyteorder(">"))
    z[...] = a
    z.attrs["element_size_um"] = list(SPACING[::-1])
    z.attrs["origin"] = list(ORIGIN)
    g.create_array("labels", shape=(4, 4), dtype="u1")
    return str(tmp / "g.zarr"), {}, False


def _inv3(tmp, a):
    return write_inv3(tmp / "v.inv3", a), {"origin": ORIGIN}, False


def _den(tmp, a):
    return write_den(tmp / "v.den", a), {"spacing": SPACING, "origin": ORIGIN}, True


ROUND_TRIPS = {
    "raw": (_raw, ("uint16", "float32", "int16", "uint8")),
    "npy": (_npy, ("uint16", "float32")),
    "nrrd": (_nrrd, ("uint16", "float32", "int16")),
    "nrrd-detached": (_nhdr, ("uint16", "float32")),
    "nrrd-gzip": (_nrrd_gz, ("uint16", "float32")),
    "nrrd-ascii": (_nrrd_ascii, ("uint16", "float32")),
    "nifti": (_nii, ("uint16", "float32", "int16")),
    "nifti-gz": (_nii_gz, ("uint16", "float32")),
    "hdf5": (_h5, ("uint16", "float32")),
    "zarr3": (_zarr3, ("uint16", "float32")),
    "zarr2-group": (_zarr2_group, ("uint16", "float32")),
    "inv3": (_inv3, ("int16", "float32")),
    "den": (_den, ("uint8",)),
}


@pytest.mark.parametrize("case,dtype", [(c, d) for c, (_, ds) in ROUND_TRIPS.items() for d in ds])
def test_round_trip(tmp_path, case, dtype):
    a = ramp(dtype=dtype)
    path, options, mapped = ROUND_TRIPS[case][0](tmp_path, a)
    with warnings.catch_warnings():
        warnings.simplefilter("error")               # no warning on clean input
        vol = open_volume(path, **options)
    check_volume(vol, a)
    assert vol.source.n_steps == 1 and vol.source.dims == DIMS
    check_boxes(vol.source, a)
    if mapped:
        assert vol.source.memory_mapped
        assert backed_by_mmap(vol.array), "whole volume should be a memory map"
        assert backed_by_mmap(vol.source.read(BOX)), "a box should be a view of the map"
        assert not vol.array.flags.writeable


@pytest.mark.parametrize("case", ["raw", "npy", "nrrd", "nifti", "den"])
def test_source_pickles_without_its_map(tmp_path, case):
    a = ramp(dtype="uint8")
    path, options, _ = ROUND_TRIPS[case][0](tmp_path, a)
    src = open_source(path, **options)
    src.read(BOX)                                    # opens the map
    blob = pickle.dumps(src)
    assert len(blob) < 4096                          # the voxels do not travel
    np.testing.assert_array_equal(pickle.loads(blob).read(BOX), sub(a))


# -- dispatch and the format table ---------------------------------------------------------

def test_every_format_row_matches_its_reader():
    for fmt in FORMATS.values():
        assert fmt.available == (fmt.requires is None or
                                 importlib.util.find_spec(fmt.requires) is not None)
        assert issubclass(fmt.reader, Source) and fmt.reader.format == fmt.name
        params = inspect.signature(fmt.reader.__init__).parameters
        keywords = {n for n, p in params.items() if p.kind is p.KEYWORD_ONLY}
        assert keywords == set(fmt.all_options), fmt.name
        assert fmt.extensions and all(e == e.lower() and e.startswith(".") for e in fmt.extensions)


@pytest.mark.parametrize("name,fmt", [("a.raw", "raw"), ("a.npy", "npy"), ("a.nrrd", "nrrd"),
                                      ("a.nhdr", "nrrd"), ("a.nii", "nifti"), ("A.NII.GZ", "nifti"),
                                      ("a.h5", "hdf5"), ("a.hdf5", "hdf5"), ("a.zarr", "zarr"),
                                      ("a.inv3", "inv3"), ("a.den", "den"), ("a.dcm", "dicom"),
                                      ("a.h5:/grp/data", "hdf5"), ("s.zarr:/0", "zarr")])
def test_detect_by_extension(name, fmt):
    assert detect_format(name).name == fmt


def test_detect_folders(tmp_path):
    need("zarr"), need("pydicom")
    path, _, _ = _zarr3(tmp_path, ramp())
    os.rename(path, tmp_path / "store")
    assert detect_format(str(tmp_path / "store")).name == "zarr"
    write_dicom_series(tmp_path / "ct", ramp(dtype=np.int16))
    assert detect_format(str(tmp_path / "ct")).name == "dicom"
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError) as ei:
        detect_format(str(tmp_path / "empty"))
    check_error(ei, tmp_path / "empty", "no volume", "format=")


def test_unknown_extension_and_missing_file(tmp_path):
    path = tmp_path / "v.xyz"
    path.write_bytes(b"1234")
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "unknown file type", "format=")
    with pytest.raises(DataFileNotFound) as ei:
        open_volume(tmp_path / "nothing.xyz")
    check_error(ei, tmp_path / "nothing.xyz", "does not exist")


def test_format_option_and_aliases(tmp_path):
    a = ramp()
    path = write_raw(tmp_path / "v.dat", a, sidecar=False)
    vol = open_volume(path, format="raw", dims=DIMS, dtype="uint16", spacing=SPACING,
                      origin=ORIGIN)
    check_volume(vol, a)
    if importlib.util.find_spec("nibabel"):
        nii = write_nifti(tmp_path / "v.nii", a)
        assert open_source(nii, format="nii").format == "nifti"
    with pytest.raises(DataError, match="unknown format 'gif'"):
        open_volume(path, format="gif")


def test_unknown_option_names_the_accepted_ones(tmp_path):
    np.save(tmp_path / "v.npy", ramp())
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "v.npy", dims=(1, 2, 3))
    check_error(ei, tmp_path / "v.npy", "no option dims", "spacing, origin")


def test_spacing_origin_overrides_every_reader(tmp_path):
    a = ramp(dtype="uint8")
    for case in ("raw", "npy", "nrrd", "nifti", "hdf5", "zarr3", "inv3", "den"):
        folder = tmp_path / case
        folder.mkdir()
        try:
            path, options, _ = ROUND_TRIPS[case][0](folder, a)
        except pytest.skip.Exception:
            continue
        options.update(spacing=(3, 2, 1), origin=(7, 8, 9))
        vol = open_volume(path, **options)
        assert vol.spacing == (3, 2, 1) and vol.origin == (7, 8, 9), case


def test_bad_box_and_time_step(tmp_path):
    np.save(tmp_path / "v.npy", ramp())
    src = open_source(tmp_path / "v.npy")
    with pytest.raises(DataError, match="outside the grid"):
        src.read(((0, 8), (0, 6), (0, 5)))
    with pytest.raises(DataError, match="time step 1 out of range"):
        src.read(None, t=1)


# -- raw ------------------------------------------------------------------------------------

def test_raw_options_override_sidecar_and_offset(tmp_path):
    a = ramp()
    path = write_raw(tmp_path / "v.raw", a, offset=100,
                     sidecar={"spacing": [9, 9, 9], "origin": ORIGIN})
    vol = open_volume(path, spacing=SPACING)
    check_volume(vol, a)
    assert backed_by_mmap(vol.array)


def test_raw_big_endian_is_converted(tmp_path):
    a = ramp(dtype=np.float32)
    path = write_raw(tmp_path / "v.raw", a, byte_order="big",
                     sidecar={"spacing": SPACING, "origin": ORIGIN})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        vol = open_volume(path)
    check_volume(vol, a)
    assert vol.array.dtype.isnative
    check_boxes(vol.source, a)
    assert not vol.source.memory_mapped


def test_raw_time_series(tmp_path):
    a = ramp(steps=3)
    path = write_raw(tmp_path / "v.raw", a, sidecar={"spacing": SPACING, "origin": ORIGIN})
    src = open_source(path)
    assert src.n_steps == 3 and src.dims == DIMS
    check_boxes(src, a)
    check_volume(open_volume(path, t=2), a[2])


def test_raw_missing_file(tmp_path):
    with pytest.raises(DataFileNotFound) as ei:
        open_volume(tmp_path / "none.raw", dims=DIMS, dtype="uint8")
    check_error(ei, tmp_path / "none.raw", "does not exist")


def test_raw_no_sidecar_no_dims(tmp_path):
    path = write_raw(tmp_path / "v.raw", ramp(), sidecar=False)
    with pytest.raises(DataError) as ei:
        open_volume(path, dtype="uint16")
    check_error(ei, path, "no dims", "v.json")


@pytest.mark.parametrize("kind,extra,truncate,actual", [("too short", b"", 10, 410),
                                                        ("too long", b"\0" * 7, 0, 427)])
def test_raw_size_mismatch(tmp_path, kind, extra, truncate, actual):
    path = write_raw(tmp_path / "v.raw", ramp(), extra=extra, truncate=truncate)
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "file size does not match", kind, f"has {actual} bytes", "needs 420 bytes")


@pytest.mark.parametrize("dtype", ["complex64", "uint128", "flaot32", "bool", "S4"])
def test_raw_unsupported_dtype(tmp_path, dtype):
    path = write_raw(tmp_path / "v.raw", ramp(), sidecar={"dtype": dtype})
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "unsupported dtype", dtype)


@pytest.mark.parametrize("dims", [[0, 6, 5], [7, -6, 5], [7, 6, 0, 2]])
def test_raw_zero_or_negative_dims(tmp_path, dims):
    path = write_raw(tmp_path / "v.raw", ramp(), sidecar={"dims": dims})
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "at least 1")


def test_raw_absurd_dims_fail_at_once(tmp_path):
    path = tmp_path / "v.raw"
    path.write_bytes(b"\0" * 1024)
    with pytest.raises(DataError) as ei:
        open_source(path, dims=[100000] * 3, dtype="uint16")
    check_error(ei, path, "file size does not match", "has 1024 bytes", str(2 * 10**15))
    with pytest.raises(DataError) as ei:
        open_source(path, dims=[2**40, 1, 1], dtype="uint8")
    check_error(ei, path, "absurd dims")


@pytest.mark.parametrize("dims", [[7, 6], [7, 6, 5, 1, 1], 7])
def test_raw_wrong_number_of_dims(tmp_path, dims):
    path = write_raw(tmp_path / "v.raw", ramp(), sidecar={"dims": dims})
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "dims")


def test_raw_nan_warning(tmp_path):
    path = write_raw(tmp_path / "v.raw", nan_volume())
    check_nan_warning(path)


def test_raw_bad_sidecar(tmp_path):
    path = write_raw(tmp_path / "v.raw", ramp())
    (tmp_path / "v.json").write_text("{dims: 3")
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, tmp_path / "v.json", "not valid JSON")
    (tmp_path / "v.json").write_text('{"dims": [7, 6, 5], "dtype": "uint16", "spaceing": 2}')
    with pytest.warns(DataWarning, match="spaceing"):
        open_volume(path)


def test_raw_bad_byte_order_and_offset(tmp_path):
    path = write_raw(tmp_path / "v.raw", ramp())
    with pytest.raises(DataError) as ei:
        open_volume(path, byte_order="middle")
    check_error(ei, path, "byte_order")
    with pytest.raises(DataError) as ei:
        open_volume(path, offset=-4)
    check_error(ei, path, "offset")


# -- npy ------------------------------------------------------------------------------------

def test_npy_defaults_time_series_fortran_and_big_endian(tmp_path):
    a = ramp(steps=2)
    np.save(tmp_path / "s.npy", a)
    src = open_source(tmp_path / "s.npy")
    assert src.n_steps == 2 and src.spacing == (1, 1, 1) and src.origin == (0, 0, 0)
    check_boxes(src, a)
    assert backed_by_mmap(src.read(BOX, 1))
    b = ramp()
    np.save(tmp_path / "f.npy", np.asfortranarray(b))
    check_boxes(open_source(tmp_path / "f.npy"), b)
    np.save(tmp_path / "b.npy", b.astype(">u2"))
    vol = open_volume(tmp_path / "b.npy")
    assert vol.dtype == np.uint16 and vol.dtype.isnative
    np.testing.assert_array_equal(vol.array, b)


def test_npy_missing_file(tmp_path):
    with pytest.raises(DataFileNotFound) as ei:
        open_volume(tmp_path / "none.npy")
    check_error(ei, tmp_path / "none.npy", "does not exist")


@pytest.mark.parametrize("kind,data,actual", [("too short", b"\0" * 410, 410),
                                              ("too long", b"\0" * 427, 427)])
def test_npy_size_mismatch(tmp_path, kind, data, actual):
    path = write_npy_header(tmp_path / "v.npy", SHAPE, "<u2", data)
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "file size does not match", kind, str(actual + 128), str(420 + 128))


def test_npy_unsupported_dtype(tmp_path):
    np.save(tmp_path / "v.npy", np.zeros(SHAPE, np.complex64))
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "v.npy")
    check_error(ei, tmp_path / "v.npy", "unsupported dtype", "complex64")


def test_npy_zero_dims(tmp_path):
    np.save(tmp_path / "v.npy", np.zeros((5, 0, 7), np.uint8))
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "v.npy")
    check_error(ei, tmp_path / "v.npy", "at least 1", "(7, 0, 5)")


def test_npy_absurd_header_fails_at_once(tmp_path):
    path = write_npy_header(tmp_path / "v.npy", (100000,) * 3, "<f4", b"\0" * 1000)
    with pytest.raises(DataError) as ei:
        open_source(path)
    check_error(ei, path, "file size does not match", "1128 bytes", str(4 * 10**15 + 128))


def test_npy_wrong_number_of_dims(tmp_path):
    np.save(tmp_path / "v.npy", np.zeros((6, 7), np.uint8))
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "v.npy")
    check_error(ei, tmp_path / "v.npy", "wrong number of dims", "(6, 7)")


def test_npy_not_npy(tmp_path):
    (tmp_path / "v.npy").write_bytes(b"hello world" * 20)
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "v.npy")
    check_error(ei, tmp_path / "v.npy", "not a valid .npy")


def test_npy_nan_warning(tmp_path):
    np.save(tmp_path / "v.npy", nan_volume())
    check_nan_warning(tmp_path / "v.npy")


# -- NRRD ------------------------------------------------------------------------------------

def test_nrrd_big_endian_time_series_and_detached_gzip(tmp_path):
    need("nrrd")
    a = ramp(dtype=np.int16, steps=2)
    path = write_nrrd(tmp_path / "t.nrrd", a, endian="big")
    src = open_source(path)
    assert src.n_steps == 2 and src.dims == DIMS
    assert src.spacing == pytest.approx(SPACING) and src.origin == pytest.approx(ORIGIN)
    check_boxes(src, a)
    b = ramp(dtype=np.float32)
    check_volume(open_volume(write_nrrd(tmp_path / "g.nhdr", b, encoding="gzip", detached=True)), b)


def test_nrrd_non_spatial_axis_first(tmp_path):
    need("nrrd")
    a = ramp(steps=3)                                # [t, z, y, x]
    interleaved = np.ascontiguousarray(np.moveaxis(a, 0, -1))   # file order t, x, y, z
    path = write_nrrd(tmp_path / "c.nrrd", interleaved,
                      fields={"sizes": "3 7 6 5", "kinds": "list domain domain domain",
                              "space directions": "none (0.5,0,0) (0,0.75,0) (0,0,2)"})
    src = open_source(path)
    assert src.dims == DIMS and src.n_steps == 3
    assert src.spacing == pytest.approx(SPACING)
    check_boxes(src, a)


def test_nrrd_bzip2_and_multi_member_gzip(tmp_path):
    need("nrrd")
    import bz2
    import gzip
    a = ramp()
    raw = a.tobytes()
    path = write_nrrd(tmp_path / "b.nrrd", a, encoding="bzip2", data=bz2.compress(raw))
    check_volume(open_volume(path), a)
    two = gzip.compress(raw[:100]) + gzip.compress(raw[100:])
    path = write_nrrd(tmp_path / "m.nrrd", a, encoding="gzip", data=two)
    check_volume(open_volume(path), a)


def test_nrrd_written_by_pynrrd(tmp_path):
    nrrd = need("nrrd")
    a = ramp()
    nrrd.write(str(tmp_path / "p.nrrd"), a, index_order="C",
               header={"encoding": "raw", "space": "left-posterior-superior",
                       "space origin": np.array(ORIGIN),
                       "space directions": np.diag(SPACING)})
    vol = open_volume(tmp_path / "p.nrrd")
    check_volume(vol, a, origin=(-ORIGIN[0], -ORIGIN[1], ORIGIN[2]))     # LPS in RAS+
    assert vol.direction == ((-1, 0, 0), (0, -1, 0), (0, 0, 1))
    assert backed_by_mmap(vol.array)


def test_nrrd_spacings_field_and_byte_skip(tmp_path):
    need("nrrd")
    a = ramp()
    path = write_nrrd(tmp_path / "s.nrrd", a, data=b"\x99" * 16 + a.tobytes(),
                      fields={"space directions": None, "space origin": None, "space": None,
                              "spacings": "0.5 0.75 2", "byte skip": "16"})
    check_volume(open_volume(path), a, origin=(0, 0, 0))


def test_nrrd_rotation_is_kept(tmp_path):
    need("nrrd")
    a = ramp()
    path = write_nrrd(tmp_path / "r.nrrd", a, directions="(0,0.5,0) (-0.75,0,0) (0,0,2)")
    vol = open_volume(path)
    assert vol.spacing == pytest.approx(SPACING)
    np.testing.assert_allclose(vol.direction, [[0, -1, 0], [1, 0, 0], [0, 0, 1]])


def test_nrrd_missing_file_and_data_file(tmp_path):
    need("nrrd")
    with pytest.raises(DataFileNotFound) as ei:
        open_volume(tmp_path / "none.nrrd")
    check_error(ei, tmp_path / "none.nrrd", "does not exist")
    path = write_nrrd(tmp_path / "d.nhdr", ramp(), detached=True)
    os.remove(tmp_path / "d.raw")
    with pytest.raises(DataFileNotFound) as ei:
        open_volume(path)
    check_error(ei, tmp_path / "d.raw", "does not exist", "d.nhdr")


@pytest.mark.parametrize("kind,cut,extra", [("too short", 10, b""), ("too long", 0, b"\0" * 3)])
def test_nrrd_size_mismatch(tmp_path, kind, cut, extra):
    need("nrrd")
    a = ramp()
    path = write_nrrd(tmp_path / "v.nrrd", a, data=a.tobytes()[:420 - cut] + extra)
    header = os.path.getsize(path) - (420 - cut + len(extra))
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "file size does not match", kind,
                f"has {header + 420 - cut + len(extra)} bytes", f"needs {header + 420} bytes",
                f"data start at byte {header}")
    gz = write_nrrd(tmp_path / "g.nrrd", a, encoding="gzip",
                    data=__import__("gzip").compress(a.tobytes()[:420 - cut] + extra))
    with pytest.raises(DataError) as ei:
        open_volume(gz)
    check_error(ei, gz, "does not match", kind, "420 bytes")


def test_nrrd_unsupported_dtype(tmp_path):
    need("nrrd")
    path = write_nrrd(tmp_path / "v.nrrd", ramp(), fields={"type": "block"})
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "unsupported dtype", "block")


def test_nrrd_zero_dims(tmp_path):
    need("nrrd")
    path = write_nrrd(tmp_path / "v.nrrd", ramp(), fields={"sizes": "7 0 5"})
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "at least 1", "(7, 0, 5)")


@pytest.mark.parametrize("encoding", ["raw", "gzip"])
def test_nrrd_absurd_dims_fail_at_once(tmp_path, encoding):
    need("nrrd")
    path = write_nrrd(tmp_path / "v.nrrd", ramp(), encoding=encoding,
                      fields={"sizes": "100000 100000 100000"})
    with pytest.raises(DataError) as ei:
        open_source(path)
    check_error(ei, path, "file size does not match", f"has {os.path.getsize(path)} bytes"
                if encoding == "raw" else "compressed bytes")
    check_claims(ei, 2 * 10**15)


def test_nrrd_wrong_number_of_dims(tmp_path):
    need("nrrd")
    a = ramp()[0]
    path = write_nrrd(tmp_path / "v.nrrd", a, directions="(0.5,0) (0,0.75)",
                      fields={"space": None, "space origin": None, "kinds": None})
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "wrong number of dims", "dimension 2")


def test_nrrd_nan_warning(tmp_path):
    need("nrrd")
    check_nan_warning(write_nrrd(tmp_path / "v.nrrd", nan_volume()))


def test_nrrd_gzip_larger_than_memory_is_refused(tmp_path, monkeypatch):
    need("nrrd")
    path = write_nrrd(tmp_path / "v.nrrd", ramp(), encoding="gzip")
    small_memory(monkeypatch, 100)
    with pytest.raises(DataError) as ei:
        open_source(path)
    check_error(ei, path, "physical memory", "420 bytes")


# -- NIfTI ------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["t.nii", "t.nii.gz"])
def test_nifti_time_series(tmp_path, name):
    need("nibabel")
    a = ramp(dtype=np.int16, steps=3)
    path = write_nifti(tmp_path / name, a)
    src = open_source(path)
    assert src.n_steps == 3 and src.dims == DIMS
    check_boxes(src, a)
    check_volume(open_volume(path, t=1), a[1])


@pytest.mark.parametrize("name", ["s.nii", "s.nii.gz"])
def test_nifti_scaling_is_applied(tmp_path, name):
    nib = need("nibabel")
    a = ramp(dtype=np.int16)
    path = patch_nifti(write_nifti(tmp_path / name, a), scl_slope=2.0, scl_inter=-5.0)
    ref = np.asanyarray(nib.load(path).dataobj).transpose(2, 1, 0)
    vol = open_volume(path)
    assert vol.dtype == np.float32
    np.testing.assert_allclose(vol.array, ref)
    np.testing.assert_array_equal(vol.array, a * 2.0 - 5.0)
    np.testing.assert_array_equal(vol.source.read(BOX), sub(a) * 2.0 - 5.0)


@pytest.mark.parametrize("affine,what", [
    ([[0, 0.75, 0, 1], [0.5, 0, 0, 2], [0, 0, 2, 3], [0, 0, 0, 1]], "rotation"),
    ([[-0.5, 0, 0, 1], [0, 0.75, 0, 2], [0, 0, 2, 3], [0, 0, 0, 1]], "flipped x"),
])
def test_nifti_oblique_affine_is_kept(tmp_path, affine, what):
    need("nibabel")
    path = write_nifti(tmp_path / "o.nii", ramp(), affine=np.array(affine, float))
    vol = open_volume(path)
    assert vol.spacing == pytest.approx(SPACING) and vol.origin == (1, 2, 3), what
    m = np.array(affine, float)[:3, :3]
    np.testing.assert_allclose(vol.direction, m / np.linalg.norm(m, axis=0))
    np.testing.assert_allclose(vol.index_to_world, affine, atol=1e-6)


def test_nifti_missing_file(tmp_path):
    need("nibabel")
    with pytest.raises(DataFileNotFound) as ei:
        open_volume(tmp_path / "none.nii.gz")
    check_error(ei, tmp_path / "none.nii.gz", "does not exist")


@pytest.mark.parametrize("kind", ["too short", "too long"])
def test_nifti_size_mismatch(tmp_path, kind):
    need("nibabel")
    path = write_nifti(tmp_path / "v.nii", ramp())
    raw = Path(path).read_bytes()
    Path(path).write_bytes(raw[:-10] if kind == "too short" else raw + b"\0" * 6)
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "file size does not match", kind, "vox_offset 352", "needs 772 bytes",
                f"has {762 if kind == 'too short' else 778} bytes")


def test_nifti_gz_truncated(tmp_path):
    need("nibabel")
    import gzip
    path = write_nifti(tmp_path / "v.nii.gz", ramp())
    raw = gzip.decompress(Path(path).read_bytes())
    Path(path).write_bytes(gzip.compress(raw[:-50]))
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path)


def test_nifti_unsupported_dtype(tmp_path):
    need("nibabel")
    path = write_nifti(tmp_path / "c.nii", np.zeros(SHAPE, np.complex64))
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "unsupported dtype", "complex64")


def test_nifti_zero_dims(tmp_path):
    need("nibabel")
    path = write_nifti_header(tmp_path / "z.nii", (7, 0, 5))
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "at least 1")


@pytest.mark.parametrize("name", ["a.nii", "a.nii.gz"])
def test_nifti_absurd_dims_fail_at_once(tmp_path, name):
    need("nibabel")
    path = write_nifti_header(tmp_path / name, (30000, 30000, 30000), data=b"\0" * 1024)
    with pytest.raises(DataError) as ei:
        open_source(path)
    check_error(ei, path, "file size does not match")
    check_claims(ei, 2 * 30000**3)


def test_nifti_wrong_number_of_dims(tmp_path):
    need("nibabel")
    path = write_nifti_header(tmp_path / "p2.nii", (7, 6), np.uint8, b"\0" * 42)
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "wrong number of dims", "(7, 6)")


@pytest.mark.parametrize("name", ["n.nii", "n.nii.gz"])
def test_nifti_nan_warning(tmp_path, name):
    need("nibabel")
    check_nan_warning(write_nifti(tmp_path / name, nan_volume()))


def test_nifti_gz_larger_than_memory_is_refused(tmp_path, monkeypatch):
    need("nibabel")
    path = write_nifti(tmp_path / "m.nii.gz", ramp())
    src = open_source(path)
    small_memory(monkeypatch, 100)
    np.testing.assert_array_equal(src.read(((0, 2), (0, 2), (0, 2))), ramp()[:2, :2, :2])
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "physical memory", "420 bytes")


# -- HDF5 ------------------------------------------------------------------------------------

def test_hdf5_choose_dataset(tmp_path):
    h5py = need("h5py")
    a, b = ramp(), ramp(dtype=np.float32)
    path = tmp_path / "two.h5"
    with h5py.File(path, "w") as f:
        f["a"] = a
        f["grp/b"] = b.astype(">f4")
        f["grp/b"].attrs["element_size_um"] = SPACING[::-1]
        f["grp/b"].attrs["origin"] = ORIGIN
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "choose one with dataset=", "/a (5, 6, 7)", "/grp/b (5, 6, 7)")
    check_volume(open_volume(path, dataset="/grp/b"), b)
    check_volume(open_volume(f"{path}:/grp/b"), b)
    check_volume(open_volume(path, dataset="a"), a, spacing=(1, 1, 1), origin=(0, 0, 0))


def test_hdf5_time_series(tmp_path):
    h5py = need("h5py")
    a = ramp(steps=2)
    with h5py.File(tmp_path / "t.h5", "w") as f:
        f["series"] = a
    src = open_source(tmp_path / "t.h5")
    assert src.n_steps == 2
    check_boxes(src, a)


def test_hdf5_missing_file(tmp_path):
    need("h5py")
    with pytest.raises(DataFileNotFound) as ei:
        open_volume(tmp_path / "none.h5")
    check_error(ei, tmp_path / "none.h5", "does not exist")


def test_hdf5_not_hdf5(tmp_path):
    need("h5py")
    (tmp_path / "v.h5").write_bytes(b"\0" * 1000)
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "v.h5")
    check_error(ei, tmp_path / "v.h5", "not a readable HDF5")


def test_hdf5_unsupported_dtype(tmp_path):
    h5py = need("h5py")
    with h5py.File(tmp_path / "c.h5", "w") as f:
        f["c"] = np.zeros(SHAPE, np.complex64)
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "c.h5")
    check_error(ei, tmp_path / "c.h5", "unsupported dtype", "complex64")


def test_hdf5_zero_dims(tmp_path):
    h5py = need("h5py")
    with h5py.File(tmp_path / "z.h5", "w") as f:
        f.create_dataset("z", shape=(5, 0, 7), dtype="u1")
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "z.h5")
    check_error(ei, tmp_path / "z.h5", "at least 1")


def test_hdf5_huge_sparse_dataset(tmp_path):
    h5py = need("h5py")
    with h5py.File(tmp_path / "h.h5", "w") as f:
        f.create_dataset("big", shape=(100000,) * 3, chunks=(16, 16, 16), dtype="u2")
    src = open_source(tmp_path / "h.h5")
    assert src.dims == (100000,) * 3
    assert src.read(((0, 4), (0, 4), (0, 4))).shape == (4, 4, 4)
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "h.h5")
    check_error(ei, tmp_path / "h.h5", "physical memory", str(2 * 10**15))


def test_hdf5_wrong_number_of_dims(tmp_path):
    h5py = need("h5py")
    with h5py.File(tmp_path / "p.h5", "w") as f:
        f["image"] = np.zeros((6, 7))
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "p.h5")
    check_error(ei, tmp_path / "p.h5", "no 3D or 4D dataset", "/image (6, 7)")
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "p.h5", dataset="image")
    check_error(ei, tmp_path / "p.h5", "wrong number of dims", "(6, 7)")
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "p.h5", dataset="nope")
    check_error(ei, tmp_path / "p.h5", "no dataset 'nope'")


def test_hdf5_nan_warning(tmp_path):
    h5py = need("h5py")
    with h5py.File(tmp_path / "n.h5", "w") as f:
        f["n"] = nan_volume()
    check_nan_warning(tmp_path / "n.h5")


# -- Zarr -------------------------------------------------------------------------------------

def test_zarr_choose_array(tmp_path):
    zarr = need("zarr")
    a = ramp()
    g = zarr.open_group(str(tmp_path / "g.zarr"), mode="w")
    for name in ("0", "1"):
        g.create_array(name, shape=a.shape, dtype=a.dtype)[...] = a
    path = str(tmp_path / "g.zarr")
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "choose one with array=", "0 (5, 6, 7)", "1 (5, 6, 7)")
    check_volume(open_volume(path, array="1"), a, spacing=(1, 1, 1), origin=(0, 0, 0))
    check_volume(open_volume(path + ":/0"), a, spacing=(1, 1, 1), origin=(0, 0, 0))
    with pytest.raises(DataError) as ei:
        open_volume(path, array="2")
    check_error(ei, path, "no array '2'")


def test_zarr_time_series(tmp_path):
    zarr = need("zarr")
    a = ramp(steps=2)
    zarr.create_array(str(tmp_path / "t.zarr"), shape=a.shape, chunks=(1, 2, 3, 4),
                      dtype=a.dtype)[...] = a
    src = open_source(tmp_path / "t.zarr")
    assert src.n_steps == 2
    check_boxes(src, a)


def test_zarr_missing_store(tmp_path):
    need("zarr")
    with pytest.raises(DataFileNotFound) as ei:
        open_volume(tmp_path / "none.zarr")
    check_error(ei, tmp_path / "none.zarr", "does not exist")


def test_zarr_not_zarr(tmp_path):
    need("zarr")
    (tmp_path / "v.zarr").mkdir()
    (tmp_path / "v.zarr" / "zarr.json").write_text("{not json")
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "v.zarr")
    check_error(ei, tmp_path / "v.zarr", "not a readable Zarr")


def test_zarr_unsupported_dtype(tmp_path):
    zarr = need("zarr")
    zarr.create_array(str(tmp_path / "c.zarr"), shape=SHAPE, dtype="complex64")
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "c.zarr")
    check_error(ei, tmp_path / "c.zarr", "unsupported dtype", "complex64")


def test_zarr_zero_dims(tmp_path):
    zarr = need("zarr")
    zarr.create_array(str(tmp_path / "z.zarr"), shape=(5, 0, 7), dtype="u1")
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "z.zarr")
    check_error(ei, tmp_path / "z.zarr", "at least 1")


def test_zarr_huge_sparse_array(tmp_path):
    zarr = need("zarr")
    zarr.create_array(str(tmp_path / "h.zarr"), shape=(100000,) * 3, chunks=(16, 16, 16),
                      dtype="u2")
    src = open_source(tmp_path / "h.zarr")
    assert src.read(((0, 4), (0, 4), (0, 4))).shape == (4, 4, 4)
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "h.zarr")
    check_error(ei, tmp_path / "h.zarr", "physical memory", str(2 * 10**15))


def test_zarr_wrong_number_of_dims(tmp_path):
    zarr = need("zarr")
    zarr.create_array(str(tmp_path / "p.zarr"), shape=(6, 7), dtype="u1")
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "p.zarr")
    check_error(ei, tmp_path / "p.zarr", "wrong number of dims", "(6, 7)")


def test_zarr_nan_warning(tmp_path):
    zarr = need("zarr")
    a = nan_volume()
    zarr.create_array(str(tmp_path / "n.zarr"), shape=a.shape, dtype=a.dtype)[...] = a
    check_nan_warning(tmp_path / "n.zarr")


# -- DICOM ------------------------------------------------------------------------------------

#: the test series' first slice position (LPS) in RAS+: x and y negated
DICOM_RAS_ORIGIN = (-ORIGIN[0], -ORIGIN[1], ORIGIN[2])


def test_dicom_round_trip_sorted_by_position(tmp_path):
    need("pydicom")
    stored = ramp(dtype=np.uint16)
    write_dicom_series(tmp_path / "ct", stored, slope=1, intercept=-1024, bits_stored=12)
    (tmp_path / "ct" / "README.txt").write_text("not DICOM")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        vol = open_volume(tmp_path / "ct")
    expected = stored.astype(np.int16) - 1024
    check_volume(vol, expected, origin=DICOM_RAS_ORIGIN)
    assert vol.direction == ((-1, 0, 0), (0, -1, 0), (0, 0, 1)) and vol.modality == "CT"
    assert vol.dtype == np.int16
    check_boxes(vol.source, expected)


def test_dicom_dtype_rules(tmp_path):
    need("pydicom")
    stored = ramp(dtype=np.uint16)
    write_dicom_series(tmp_path / "f", stored, slope=0.5, intercept=-10)
    vol = open_volume(tmp_path / "f")
    assert vol.dtype == np.float32
    np.testing.assert_array_equal(vol.array, stored * 0.5 - 10)
    write_dicom_series(tmp_path / "w", stored, slope=1, intercept=-1024)   # 16 stored bits
    assert open_volume(tmp_path / "w").dtype == np.float32                 # 65535-1024 > int16
    signed = ramp(dtype=np.int16) - 500
    write_dicom_series(tmp_path / "s", signed)
    vol = open_volume(tmp_path / "s")
    assert vol.dtype == np.int16
    np.testing.assert_array_equal(vol.array, signed)


def test_dicom_descending_positions_and_single_file_path(tmp_path):
    need("pydicom")
    stored = ramp(dtype=np.int16)
    pos = [(ORIGIN[0], ORIGIN[1], ORIGIN[2] + (4 - k) * 2.0) for k in range(5)]
    files = write_dicom_series(tmp_path / "d", stored, positions=pos)
    vol = open_volume(files[0])                     # a file of the series opens its series
    check_volume(vol, stored[::-1], origin=DICOM_RAS_ORIGIN)


def test_dicom_several_series(tmp_path):
    need("pydicom")
    a = ramp(dtype=np.int16)
    write_dicom_series(tmp_path / "m", a, series_uid="1.2.3.4", series_number=3, prefix="a",
                       description="head")
    write_dicom_series(tmp_path / "m", a + 1, series_uid="1.2.3.5", series_number=4, prefix="b",
                       description="neck")
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "m")
    check_error(ei, tmp_path / "m", "2 DICOM series", "series=", "1.2.3.4", "1.2.3.5", "head",
                "neck")
    np.testing.assert_array_equal(open_volume(tmp_path / "m", series="1.2.3.5").array, a + 1)
    np.testing.assert_array_equal(open_volume(tmp_path / "m", series=3).array, a)
    with pytest.raises(DataError, match="no DICOM series '9'"):
        open_volume(tmp_path / "m", series="9")


def test_dicom_non_uniform_spacing(tmp_path):
    need("pydicom")
    pos = [(0, 0, z) for z in (0.0, 1.0, 2.0, 4.0, 5.0)]
    write_dicom_series(tmp_path / "u", ramp(dtype=np.int16), positions=pos)
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "u")
    check_error(ei, tmp_path / "u", "not uniform", "from 1 to 2")


def test_dicom_duplicate_positions(tmp_path):
    need("pydicom")
    pos = [(0, 0, z) for z in (0.0, 1.0, 1.0, 2.0, 3.0)]
    write_dicom_series(tmp_path / "u", ramp(dtype=np.int16), positions=pos)
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "u")
    check_error(ei, tmp_path / "u", "same position")


def test_dicom_oblique_is_kept_in_ras(tmp_path):
    need("pydicom")
    c, s = np.cos(0.3), np.sin(0.3)
    write_dicom_series(tmp_path / "o", ramp(dtype=np.int16), orientation=(c, s, 0, -s, c, 0))
    vol = open_volume(tmp_path / "o")
    assert vol.spacing == pytest.approx(SPACING)
    # LPS row/column directions, x and y negated into RAS
    np.testing.assert_allclose(vol.direction, [[-c, s, 0], [-s, -c, 0], [0, 0, 1]], atol=1e-9)
    assert vol.origin == pytest.approx((-ORIGIN[0], -ORIGIN[1], ORIGIN[2]))


def test_dicom_missing_and_empty_folder(tmp_path):
    need("pydicom")
    with pytest.raises(DataFileNotFound) as ei:
        open_volume(tmp_path / "none", format="dicom")
    check_error(ei, tmp_path / "none", "does not exist")
    (tmp_path / "e").mkdir()
    (tmp_path / "e" / "notes.txt").write_text("hello")
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "e", format="dicom")
    check_error(ei, tmp_path / "e", "no DICOM image files")


def test_dicom_pixel_data_size_mismatch(tmp_path):
    need("pydicom")

    def cut(k, ds):
        if k == 2:
            ds.PixelData = ds.PixelData[:-20]
    files = write_dicom_series(tmp_path / "s", ramp(dtype=np.int16), edit=cut, shuffle=False)
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "s")
    check_error(ei, files[2], "size does not match", "too short", "pixel data has 64 bytes",
                "needs 84 bytes")


def test_dicom_unsupported_dtype(tmp_path):
    need("pydicom")

    def rgb(k, ds):
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 3, "RGB"
    write_dicom_series(tmp_path / "c", ramp(dtype=np.uint8), edit=rgb)
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "c")
    check_error(ei, tmp_path / "c", "unsupported dtype", "3 samples per pixel")


def test_dicom_zero_dims(tmp_path):
    need("pydicom")

    def empty(k, ds):
        ds.Rows, ds.PixelData = 0, b""
    write_dicom_series(tmp_path / "z", ramp(dtype=np.int16), edit=empty)
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "z")
    check_error(ei, tmp_path / "z", "zero dims", "Rows 0")


def test_dicom_single_slice(tmp_path):
    need("pydicom")
    write_dicom_series(tmp_path / "one", ramp(dtype=np.int16)[:1])
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "one")
    check_error(ei, tmp_path / "one", "wrong number of dims", "single slice")


# -- InVesalius .inv3 ------------------------------------------------------------------------

def test_inv3_missing_file(tmp_path):
    with pytest.raises(DataFileNotFound) as ei:
        open_volume(tmp_path / "none.inv3")
    check_error(ei, tmp_path / "none.inv3", "does not exist")


@pytest.mark.parametrize("kind,delta", [("too short", -10), ("too long", 6)])
def test_inv3_size_mismatch(tmp_path, kind, delta):
    a = ramp(dtype=np.int16)
    data = a.tobytes()[:420 + delta] if delta < 0 else a.tobytes() + b"\0" * delta
    path = write_inv3(tmp_path / "v.inv3", a, data=data)
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "matrix.dat", "file size does not match", kind,
                f"has {420 + delta} bytes", "needs 420 bytes")


def test_inv3_unsupported_dtype(tmp_path):
    path = write_inv3(tmp_path / "v.inv3", ramp(dtype=np.int16), dtype="complex64")
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "unsupported dtype", "complex64")


def test_inv3_zero_dims(tmp_path):
    path = write_inv3(tmp_path / "v.inv3", ramp(dtype=np.int16), shape=[0, 6, 7])
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "at least 1")


def test_inv3_absurd_dims(tmp_path):
    path = write_inv3(tmp_path / "v.inv3", ramp(dtype=np.int16), shape=[100000] * 3)
    with pytest.raises(DataError) as ei:
        open_source(path)
    check_error(ei, path, "file size does not match", str(2 * 10**15))


def test_inv3_wrong_number_of_dims(tmp_path):
    path = write_inv3(tmp_path / "v.inv3", ramp(dtype=np.int16), shape=[30, 14])
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "wrong number of dims")


def test_inv3_nan_warning(tmp_path):
    check_nan_warning(write_inv3(tmp_path / "v.inv3", nan_volume()), origin=ORIGIN)


def test_inv3_larger_than_memory_is_refused(tmp_path, monkeypatch):
    path = write_inv3(tmp_path / "v.inv3", ramp(dtype=np.int16))
    small_memory(monkeypatch, 100)
    with pytest.raises(DataError) as ei:
        open_source(path)
    check_error(ei, path, "physical memory")


def test_inv3_not_a_project(tmp_path):
    (tmp_path / "v.inv3").write_bytes(b"garbage" * 10)
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "v.inv3")
    check_error(ei, tmp_path / "v.inv3", "not a readable InVesalius")


# -- VolPack .den ------------------------------------------------------------------------------

def test_den_big_endian_header(tmp_path):
    a = ramp(dtype=np.uint8)
    vol = open_volume(write_den(tmp_path / "b.den", a, byte_order="big"), spacing=SPACING,
                      origin=ORIGIN)
    check_volume(vol, a)
    assert backed_by_mmap(vol.array)


def test_den_missing_file(tmp_path):
    with pytest.raises(DataFileNotFound) as ei:
        open_volume(tmp_path / "none.den")
    check_error(ei, tmp_path / "none.den", "does not exist")


@pytest.mark.parametrize("kind,extra,truncate", [("too short", b"", 10), ("too long", b"\0" * 5, 0)])
def test_den_size_mismatch(tmp_path, kind, extra, truncate):
    path = write_den(tmp_path / "v.den", ramp(dtype=np.uint8), extra=extra, truncate=truncate)
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "file size does not match", kind,
                f"has {62 + 210 + len(extra) - truncate} bytes", "needs 272 bytes")


@pytest.mark.parametrize("sizes", [(7, 0, 5), (7, 6, -5)])
def test_den_zero_or_negative_dims(tmp_path, sizes):
    path = write_den(tmp_path / "v.den", ramp(dtype=np.uint8), sizes=sizes, count=0)
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "at least 1")


def test_den_absurd_dims_fail_at_once(tmp_path):
    path = write_den(tmp_path / "v.den", ramp(dtype=np.uint8), sizes=(32767,) * 3,
                     count=(32767**3) % 2**31)
    with pytest.raises(DataError) as ei:
        open_source(path)
    check_error(ei, path, "inconsistent .den header")
    path = write_den(tmp_path / "w.den", ramp(dtype=np.uint8), sizes=(1000, 1000, 1000))
    with pytest.raises(DataError) as ei:
        open_source(path)
    check_error(ei, path, "file size does not match", str(62 + 10**9))


def test_den_not_den(tmp_path):
    path = write_den(tmp_path / "v.den", ramp(dtype=np.uint8), version=7)
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "not a VolPack")


# -- real data (shared/DATA.md), when installed ---------------------------------------------------

CRANIUM = "/usr/share/doc/invesalius-examples/examples/Cranium.inv3"
BRAIN = "/usr/share/doc/libvolpack1-dev/examples/brainsmall.den"


def _package_file(package, relative):
    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        pytest.skip(f"{package} is not installed")
    path = os.path.join(spec.submodule_search_locations[0], relative)
    if not os.path.exists(path):
        pytest.skip(f"{path} is absent")
    return path


@pytest.mark.skipif(not os.path.exists(CRANIUM), reason="apt-get install invesalius-examples")
def test_real_invesalius_head_ct():
    vol = open_volume(CRANIUM)
    assert vol.array.shape == (108, 256, 256) and vol.dims == (256, 256, 108)
    assert vol.dtype == np.int16
    assert vol.spacing == pytest.approx((0.957, 0.957, 1.5), abs=1e-3)
    assert vol.array.min() == -1024 and vol.array.max() == 2986
    brick = vol.source.read(((100, 140), (60, 90), (50, 58)))
    np.testing.assert_array_equal(brick, vol.array[50:58, 60:90, 100:140])


@pytest.mark.skipif(not os.path.exists(BRAIN), reason="apt-get install libvolpack1-dev")
def test_real_volpack_brain():
    vol = open_volume(BRAIN)
    assert vol.array.shape == (84, 128, 128) and vol.dtype == np.uint8
    assert vol.spacing == (1, 1, 1)
    assert backed_by_mmap(vol.array)
    assert 0 < vol.array.mean() < 255


def test_real_nibabel_example4d():
    need("nibabel")
    path = _package_file("nibabel", "tests/data/example4d.nii.gz")
    src = open_source(path)  # its affine is oblique: kept as the orientation
    assert src.direction != ((1, 0, 0), (0, 1, 0), (0, 0, 1))
    assert src.dims == (128, 96, 24) and src.n_steps == 2 and src.dtype == np.int16
    assert src.spacing == pytest.approx((2, 2, 2.2), abs=1e-5)
    import nibabel as nib
    ref = np.asanyarray(nib.load(path).dataobj)
    np.testing.assert_array_equal(src.volume(1).array, ref[..., 1].transpose(2, 1, 0))


def test_real_mni_template():
    path = _package_file("nilearn",
                         "datasets/data/mni_icbm152_t1_tal_nlin_sym_09a_converted.nii.gz")
    need("nibabel")
    src = open_source(path)
    assert src.dims == (197, 233, 189) and src.dtype == np.uint8
    assert src.spacing == pytest.approx((1, 1, 1))

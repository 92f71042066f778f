"""Damaged files: every reader survives truncation and random header bytes.

For each format a small valid file is written, then cut short at many points
and overwritten with random bytes in its header; ``diaphane render`` on each
copy must either render or exit with status 2 and exactly one
``diaphane: error:`` line naming the input — never a traceback, a crash or a
hang — and must leave the file as it was.  Each format runs in a process of
its own (tests/fuzz_harness.py), so a crash in a reader's library fails the
test instead of the suite; the cases are fixed by a seed, and each is bounded
by an alarm.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from io_helpers import (ORIGIN, SPACING, ramp, write_den, write_dicom_series, write_inv3, write_nifti, write_nrrd,
                        write_raw)

HERE = os.path.dirname(os.path.abspath(__file__))


def _npy(d):
    p = str(d / "v.npy")
    np.save(p, ramp())
    return p, p


def _raw(d):
    p = str(d / "v.raw")
    write_raw(p, ramp(), sidecar={"dims": [7, 6, 5], "dtype": "uint16", "spacing": list(SPACING)})
    return p, p


def _raw_sidecar(d):
    p, _ = _raw(d)
    return p, p[:-4] + ".json"


def _nrrd(d):
    p = write_nrrd(d / "v.nrrd", ramp())
    return p, p


def _nrrd_gzip(d):
    p = write_nrrd(d / "g.nrrd", ramp(), encoding="gzip")
    return p, p


def _nifti(d):
    p = write_nifti(d / "v.nii", ramp(dtype=np.int16))
    return p, p


def _nifti_gz(d):
    p = write_nifti(d / "v.nii.gz", ramp(dtype=np.int16))
    return p, p


def _hdf5(d):
    import h5py
    p = str(d / "v.h5")
    with h5py.File(p, "w") as f:
        f.create_dataset("data", data=ramp(), chunks=(2, 3, 4), compression="gzip")
    return p, p


def _zarr(d):
    import zarr
    p = str(d / "v.zarr")
    zarr.create_array(p, shape=(5, 6, 7), chunks=(5, 6, 7), dtype="u2", zarr_format=2)[...] = ramp()
    return p, os.path.join(p, ".zarray")


def _zarr_chunk(d):
    p, _ = _zarr(d)
    return p, os.path.join(p, "0.0.0")


def _dicom(d):
    files = write_dicom_series(d / "ct", ramp(dtype=np.int16), shuffle=False)
    return str(d / "ct"), files[2]


def _inv3(d):
    p = write_inv3(d / "v.inv3", ramp(dtype=np.int16))
    return p, p


def _den(d):
    p = write_den(d / "v.den", ramp(dtype=np.uint8))
    return p, p


def _ome_zarr(d):
    from test_formats import write_ome
    p = write_ome(d / "v.ome.zarr", [ramp()], "0.5")
    return p, os.path.join(p, "zarr.json")


def _tiff(d):
    import tifffile
    p = str(d / "v.tif")
    tifffile.imwrite(p, ramp(), imagej=True, metadata={"spacing": 2.0, "axes": "ZYX"})
    return p, p


def _netcdf(d):
    from test_formats import write_nc
    p = write_nc(d / "v.nc", ramp(dtype=np.float32))
    return p, p


def _mrc(d):
    import mrcfile
    p = str(d / "v.mrc")
    with mrcfile.new(p) as m:
        m.set_data(ramp(dtype=np.float32))
        m.voxel_size = SPACING
    return p, p


def _mha(d):
    import SimpleITK as sitk
    img = sitk.GetImageFromArray(ramp(dtype=np.int16))
    img.SetSpacing(SPACING)
    img.SetOrigin(ORIGIN)
    p = str(d / "v.mha")
    sitk.WriteImage(img, p)
    return p, p


#: format -> (writer, module it needs, bytes of header to damage)
CASES = {
    "raw": (_raw, None, 64), "raw-sidecar": (_raw_sidecar, None, 200), "npy": (_npy, None, 128),
    "nrrd": (_nrrd, "nrrd", 300), "nrrd-gzip": (_nrrd_gzip, "nrrd", 400), "nifti": (_nifti, "nibabel", 352),
    "nifti-gz": (_nifti_gz, "nibabel", 200), "hdf5": (_hdf5, "h5py", 2048), "zarr": (_zarr, "zarr", 400),
    "zarr-chunk": (_zarr_chunk, "zarr", 64), "dicom": (_dicom, "pydicom", 600), "inv3": (_inv3, None, 400),
    "den": (_den, None, 62), "ome-zarr": (_ome_zarr, "ome_zarr", 1200), "tiff": (_tiff, "tifffile", 400),
    "netcdf": (_netcdf, "netCDF4", 2048), "mrc": (_mrc, "mrcfile", 1024), "metaimage": (_mha, "SimpleITK", 300),
}


def damages(size: int, header: int, seed: int) -> list:
    rng = np.random.default_rng(seed)
    head = min(header, size)
    cuts = sorted({0, 1, 2, 4, 8, 16, head // 2, head - 1, head, head + 1, size // 2, size - 1} - {size})
    cuts = [c for c in cuts if 0 <= c < size]
    out: list = [["cut", int(c)] for c in cuts]
    for _ in range(14):
        n = int(rng.integers(1, 9))
        off = int(rng.integers(0, max(1, head - n)))
        out.append(["bytes", off, rng.integers(0, 256, n, dtype=np.uint8).tobytes().hex()])
    return out


@pytest.mark.parametrize("name", list(CASES))
def test_damaged_files_end_in_one_error_line(tmp_path, name):
    writer, module, header = CASES[name]
    if module is not None:
        pytest.importorskip(module, reason=f"{module} is needed to write the {name} file")
    inp, target = writer(tmp_path)
    cases = damages(os.path.getsize(target), header, seed=sum(map(ord, name)))
    (tmp_path / "cases.json").write_text(json.dumps(cases))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([HERE, os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, os.path.join(HERE, "fuzz_harness.py"), inp, target,
                           str(tmp_path / "cases.json")], capture_output=True, text=True, timeout=300, env=env)
    lines = [json.loads(ln) for ln in proc.stdout.splitlines() if ln.startswith("{")]
    assert proc.returncode == 0 and len(lines) == len(cases), \
        f"{name}: the harness died after {len(lines)} of {len(cases)} cases (status {proc.returncode}): " \
        f"{proc.stderr[-2000:]}"
    bad = []
    for r in lines:
        errors = [ln for ln in r["stderr"] if ln.startswith("diaphane: error:")]
        others = [ln for ln in r["stderr"] if not ln.startswith(("diaphane: error:", "diaphane: warning:"))]
        ok = r["unchanged"] and not others and (
            r["rc"] == 0 and not errors or r["rc"] == 2 and len(errors) == 1 and any(os.path.basename(p) in errors[0] for p in (inp, target)))
        if not ok:
            bad.append(r)
    assert not bad, f"{name}: {len(bad)} of {len(cases)} damaged files misbehaved, e.g. " + \
        json.dumps(bad[:3], indent=1)[:3000]

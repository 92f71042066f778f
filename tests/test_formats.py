"""The readers of OME-Zarr, TIFF, NetCDF, MRC and MetaImage.

Each file is written by the format's own library; it must round-trip to the
same array and spacing, render the same image as the same voxels in memory,
read a sub-box without reading the rest (the source counts what it fetched),
and fail with a one-line error naming the file.
"""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest

import diaphane
from diaphane.errors import DataError
from diaphane.io import FORMATS, detect_format, open_source, open_volume

from io_helpers import BOX, DIMS, ORIGIN, SHAPE, SPACING, ramp, sub


def need(module):
    return pytest.importorskip(module, reason=f"pip install {module} (the io extra) to test its reader")


def box_voxels(box=BOX):
    return int(np.prod([hi - lo for lo, hi in box]))


def same_render(vol, a, spacing=SPACING, origin=ORIGIN):
    """The volume renders the image of its voxels held in memory (as a .npy would)."""
    ref = diaphane.Volume(np.ascontiguousarray(a), spacing, origin, vol.direction)
    lo, hi = ref.value_range
    tf = diaphane.TransferFunction.preset("viridis", (lo, hi), "linear", 0.3)
    cam = diaphane.Camera.fit(ref)
    x, y = diaphane.render(vol, cam, tf, 24, 20), diaphane.render(ref, cam, tf, 24, 20)
    assert x.rgba[..., 3].max() > 0 and np.array_equal(x.rgba, y.rgba)


def check_error(ei, path, *words):
    msg = str(ei.value)
    assert "\n" not in msg and msg.startswith(str(path)), msg
    for w in words:
        assert w in msg, (w, msg)


# -- OME-Zarr ---------------------------------------------------------------------------------

def write_ome(path, levels, version, scale=(2.0, 0.75, 0.5), translation=(10.0, 4.5, -3.0), axes="zyx"):
    need("ome_zarr")
    import zarr
    from ome_zarr.format import FormatV04, FormatV05
    with warnings.catch_warnings():
        # the module's own default argument (a deprecated Scaler) warns at import
        warnings.filterwarnings("ignore", message=".*deprecated class Scaler", category=DeprecationWarning)
        from ome_zarr.writer import write_multiscale
    fmt = FormatV04() if version == "0.4" else FormatV05()
    group = zarr.open_group(str(path), mode="w", zarr_format=2 if version == "0.4" else 3)
    lead = len(axes) - 3
    transforms = [[{"type": "scale", "scale": [1.0] * lead + [s * 2 ** k for s in scale]},
                   {"type": "translation", "translation": [0.0] * lead + [t + (2 ** k - 1) / 2 * s
                                                                         for t, s in zip(translation, scale)]}]
                  for k in range(len(levels))]
    # ome-zarr derives each level's scale from `scale` (its `coordinate_transformations`
    # argument is deprecated) and writes no translation: the NGFF placement this
    # test needs goes into the metadata afterwards, as a writer of the spec would put it
    write_multiscale(levels, group, fmt=fmt, axes=list(axes),
                     scale=dict(zip(axes, [1.0] * lead + list(scale))),
                     storage_options={"chunks": levels[0].shape[:lead] + (2, 3, 4)})
    attrs = group.attrs.asdict()
    ms = (attrs["ome"] if "ome" in attrs else attrs)["multiscales"][0]
    for ds, tr in zip(ms["datasets"], transforms):
        ds["coordinateTransformations"] = tr
    group.attrs.update(attrs)
    return str(path)


def pyramid(a):
    return [a, np.ascontiguousarray(a[..., ::2, ::2, ::2])]


@pytest.mark.parametrize("version", ["0.4", "0.5"])
def test_ome_zarr_levels_scale_and_sub_boxes(tmp_path, version):
    need("zarr")
    a = ramp(dtype=np.uint16)
    path = write_ome(tmp_path / f"img{version}.ome.zarr", pyramid(a), version)
    assert detect_format(path).name == "ome-zarr"
    vol = open_volume(path)
    assert vol.source.level == 0 and vol.source.info["levels"] == 2
    np.testing.assert_array_equal(vol.array, a)
    assert vol.spacing == pytest.approx(SPACING) and vol.origin == pytest.approx(ORIGIN)
    same_render(vol, a)
    src = open_source(path)
    np.testing.assert_array_equal(src.read(BOX), sub(a))
    assert src.fetched == box_voxels()
    coarse = open_volume(path, level=1)
    np.testing.assert_array_equal(coarse.array, a[::2, ::2, ::2])
    assert coarse.spacing == pytest.approx([2 * s for s in SPACING])
    assert coarse.origin == pytest.approx([o + s / 2 for o, s in zip(ORIGIN, SPACING)])   # NGFF half-voxel shift
    # a memory budget below level 0's size picks the coarser level
    assert open_source(path, budget=a.nbytes - 1).level == 1
    with pytest.raises(DataError) as ei:
        open_source(path, level=2)
    check_error(ei, path, "no level 2", "0..1")
    with pytest.raises(DataError) as ei:
        open_source(path, budget=16)
    check_error(ei, path, "memory budget")


def test_ome_zarr_time_and_channels(tmp_path):
    need("zarr")
    a = np.stack([np.stack([ramp(dtype=np.uint16) + 1000 * t + 10000 * c for c in range(2)]) for t in range(3)])
    path = write_ome(tmp_path / "tc.ome.zarr", [a], "0.4", axes="tczyx")
    src = open_source(path, channel=1)
    assert src.n_steps == 3 and src.n_channels == 2
    np.testing.assert_array_equal(src.read(BOX, t=2), sub(a[2, 1]))
    both = open_source(path)
    np.testing.assert_array_equal(both.read_channels(BOX, t=1), a[1][:, 1:5, 1:4, 2:6])
    with pytest.raises(DataError) as ei:
        both.read(BOX)
    check_error(ei, path, "2 channels", "channel=")
    with pytest.raises(DataError) as ei:
        open_source(path, channel=5)
    check_error(ei, path, "no channel 5")


def test_ome_zarr_bad_metadata(tmp_path):
    zarr = need("zarr")
    g = zarr.open_group(str(tmp_path / "bad.ome.zarr"), mode="w", zarr_format=2)
    g.attrs["multiscales"] = [{"axes": ["y", "x"], "datasets": [{"path": "0"}]}]
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "bad.ome.zarr")
    check_error(ei, tmp_path / "bad.ome.zarr", "wrong number of dims")
    g.attrs["multiscales"] = [{"axes": ["z", "y", "x"], "datasets": [{"path": "missing"}]}]
    with pytest.raises(DataError) as ei:
        open_volume(tmp_path / "bad.ome.zarr")
    check_error(ei, tmp_path / "bad.ome.zarr", "no level array 'missing'")


# -- TIFF -------------------------------------------------------------------------------------

def test_tiff_stack_imagej_voxel_size_and_pages(tmp_path):
    tifffile = need("tifffile")
    a = ramp(dtype=np.uint16)
    path = str(tmp_path / "stack.tif")
    tifffile.imwrite(path, a, imagej=True, resolution=(1 / SPACING[0], 1 / SPACING[1]),
                     metadata={"spacing": SPACING[2], "unit": "um", "axes": "ZYX"})
    vol = open_volume(path, origin=ORIGIN)
    np.testing.assert_array_equal(vol.array, a)
    assert vol.spacing == pytest.approx(SPACING, rel=1e-5)
    same_render(vol, a, spacing=vol.spacing)
    src = open_source(path)
    np.testing.assert_array_equal(src.read(BOX), sub(a))
    assert src.fetched == BOX[2][1] - BOX[2][0]          # only the pages of the box's slices


def test_tiff_ome_channels_and_time(tmp_path):
    tifffile = need("tifffile")
    a = np.stack([np.stack([ramp(dtype=np.uint8) + 10 * t + 50 * c for c in range(2)]) for t in range(2)])
    a = a.transpose(0, 2, 1, 3, 4)                       # T Z C Y X
    path = str(tmp_path / "tc.ome.tif")
    tifffile.imwrite(path, a, metadata={"axes": "TZCYX", "PhysicalSizeX": 0.5, "PhysicalSizeY": 0.75,
                                        "PhysicalSizeZ": 2.0})
    src = open_source(path, channel=1)
    assert src.n_steps == 2 and src.spacing == pytest.approx(SPACING)
    np.testing.assert_array_equal(src.read(BOX, t=1), sub(a[1, :, 1]))
    both = open_source(path)
    np.testing.assert_array_equal(both.read_channels(BOX, t=1), np.stack([sub(a[1, :, c]) for c in range(2)]))
    with pytest.raises(DataError) as ei:
        both.read(BOX)
    check_error(ei, path, "2 channels", "channel=")


def test_tiff_folder_of_slices(tmp_path):
    tifffile = need("tifffile")
    a = ramp(dtype=np.int16)
    folder = tmp_path / "slices"
    folder.mkdir()
    for k in range(a.shape[0]):
        tifffile.imwrite(str(folder / f"img{k + 1}.tif"), a[k])    # img1 .. img5: natural order
    (folder / "notes.txt").write_text("not a slice")
    assert detect_format(str(folder)).name == "tiff"
    vol = open_volume(folder)
    np.testing.assert_array_equal(vol.array, a)
    src = open_source(folder)
    np.testing.assert_array_equal(src.read(BOX), sub(a))
    assert src.fetched == BOX[2][1] - BOX[2][0]
    tifffile.imwrite(str(folder / "img9.tif"), a[0, :3])
    with pytest.raises(DataError) as ei:
        open_volume(folder)
    check_error(ei, folder / "img9.tif", "differs from the first")


def test_tiff_refusals(tmp_path):
    tifffile = need("tifffile")
    p2 = str(tmp_path / "flat.tif")
    tifffile.imwrite(p2, ramp()[0])
    with pytest.raises(DataError) as ei:
        open_volume(p2)
    check_error(ei, p2, "wrong number of dims")
    prgb = str(tmp_path / "rgb.tif")
    tifffile.imwrite(prgb, np.zeros((3, 4, 5, 3), np.uint8), photometric="rgb")
    with pytest.raises(DataError) as ei:
        open_volume(prgb)
    check_error(ei, prgb, "grey-scale")


# -- NetCDF -----------------------------------------------------------------------------------

def write_nc(path, a, coords=True, lat_descending=False):
    xr = need("xarray")
    need("netCDF4")
    nt = a.shape[0] if a.ndim == 4 else None
    z, y, x = a.shape[-3:]
    c = {}
    if coords:
        c = {"lev": ORIGIN[2] + SPACING[2] * np.arange(z), "lat": ORIGIN[1] + SPACING[1] * np.arange(y),
             "lon": ORIGIN[0] + SPACING[0] * np.arange(x)}
        if lat_descending:
            c["lat"] = c["lat"][::-1]
    dims = ("lev", "lat", "lon") if nt is None else ("time", "lev", "lat", "lon")
    if nt is not None:
        c["time"] = np.arange(nt) * 6.0
    xr.Dataset({"temp": (dims, a), "mask2d": (("lat", "lon"), np.zeros((y, x)))}, coords=c).to_netcdf(
        str(path), engine="netcdf4")
    return str(path)


def test_netcdf_variable_coordinates_and_time(tmp_path):
    a = ramp(dtype=np.float32, steps=3)
    path = write_nc(tmp_path / "clim.nc", a)
    src = open_source(path)                  # the only 3D/4D variable
    assert src.variable == "temp" and src.n_steps == 3
    assert src.spacing == pytest.approx(SPACING) and src.origin == pytest.approx(ORIGIN)
    np.testing.assert_array_equal(src.read(BOX, t=2), sub(a[2]))
    assert src.fetched == box_voxels()
    vol = open_volume(path + ":temp", t=1)
    same_render(vol, a[1])
    with pytest.raises(DataError) as ei:
        open_source(path, variable="mask2d")
    check_error(ei, path, "wrong number of dims", "mask2d")
    with pytest.raises(DataError) as ei:
        open_source(path + ":nope")
    check_error(ei, path, "no variable 'nope'")


def test_netcdf_descending_latitudes_are_a_flip(tmp_path):
    a = ramp(dtype=np.float32)
    path = write_nc(tmp_path / "desc.nc", a, lat_descending=True)
    vol = open_volume(path)
    assert vol.direction == ((1, 0, 0), (0, -1, 0), (0, 0, 1))
    ny = a.shape[1]
    assert vol.origin[1] == pytest.approx(ORIGIN[1] + (ny - 1) * SPACING[1])
    flipped = diaphane.Volume(np.ascontiguousarray(a[:, ::-1]), SPACING, ORIGIN)   # the same world, ascending
    np.testing.assert_allclose(vol.bounds, flipped.bounds)


def test_netcdf_irregular_axis_is_named(tmp_path):
    xr = need("xarray")
    need("netCDF4")
    a = ramp(dtype=np.float32)
    path = str(tmp_path / "irr.nc")
    xr.Dataset({"v": (("z", "y", "x"), a)}, coords={"y": [0, 1, 2, 4, 8, 16]}).to_netcdf(path, engine="netcdf4")
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "dimension 'y'", "not evenly spaced")


# -- MRC --------------------------------------------------------------------------------------

def test_mrc_round_trip_voxel_size_and_mmap(tmp_path):
    mrcfile = need("mrcfile")
    a = ramp(dtype=np.float32)
    path = str(tmp_path / "map.mrc")
    with mrcfile.new(path) as m:
        m.set_data(a)
        m.voxel_size = SPACING
        m.header.origin = ORIGIN
    vol = open_volume(path)
    np.testing.assert_array_equal(vol.array, a)
    assert vol.spacing == pytest.approx(SPACING) and vol.origin == pytest.approx(ORIGIN)
    assert isinstance(vol.array.base, np.memmap) or isinstance(vol.array, np.memmap)
    same_render(vol, a)
    np.testing.assert_array_equal(vol.source.read_brick(BOX), sub(a))
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) - 100)
    with pytest.raises(DataError) as ei:
        open_volume(path)
    check_error(ei, path, "MRC")


def test_mrc_permuted_axes_are_a_view(tmp_path):
    mrcfile = need("mrcfile")
    a = ramp(dtype=np.int16)
    path = str(tmp_path / "perm.mrc")
    with mrcfile.new(path) as m:
        m.set_data(np.ascontiguousarray(a.transpose(2, 1, 0)))   # stored x-slowest: sections are x
        m.header.mapc, m.header.mapr, m.header.maps = 3, 2, 1
    src = open_source(path)
    assert src.dims == DIMS
    np.testing.assert_array_equal(src.read(None), a)
    np.testing.assert_array_equal(src.read_brick(BOX), sub(a))


# -- MetaImage --------------------------------------------------------------------------------

@pytest.mark.parametrize("ext", [".mha", ".mhd"])
def test_metaimage_round_trip_in_ras(tmp_path, ext):
    sitk = need("SimpleITK")
    a = ramp(dtype=np.int16)
    img = sitk.GetImageFromArray(a)
    img.SetSpacing(SPACING)
    img.SetOrigin(ORIGIN)            # ITK's LPS
    path = str(tmp_path / f"img{ext}")
    sitk.WriteImage(img, path)
    vol = open_volume(path)
    np.testing.assert_array_equal(vol.array, a)
    assert vol.spacing == pytest.approx(SPACING)
    assert vol.origin == pytest.approx((-ORIGIN[0], -ORIGIN[1], ORIGIN[2]))
    assert vol.direction == ((-1, 0, 0), (0, -1, 0), (0, 0, 1))
    same_render(vol, a, origin=vol.origin)
    src = open_source(path)
    np.testing.assert_array_equal(src.read(BOX), sub(a))
    assert src.fetched == box_voxels()
    if ext == ".mhd":
        raw = path[:-4] + ".raw"
        with open(raw, "r+b") as f:
            f.truncate(10)
        with pytest.raises(DataError) as ei:
            open_volume(path)
        check_error(ei, path, "too short")


def test_every_new_format_is_in_the_table():
    for name in ("ome-zarr", "tiff", "netcdf", "mrc", "metaimage"):
        assert name in FORMATS and FORMATS[name].reader.format == name
    assert SHAPE == (5, 6, 7)

//! Image kernels for Python: partial images to numpy, the projections' colour
//! map, 8-bit conversion, PNG (both ways), byte shuffling, blending of rectangles, run-length coding, and
//! the screen rectangle of a box.

use numpy::{IntoPyArray, PyArray1, PyArrayMethods, PyReadonlyArray2, PyReadonlyArray3, PyReadwriteArray3,
            PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use diaphane_core::backend::RenderParams;
use diaphane_core::geom::Vec3;
use diaphane_core::image::{self as dimage, sparse, PartialData};
use diaphane_core::scene::methods::Blend;

use crate::args::{camera_of, method_of, rect_of, table_of, CameraArg, TfArg};
use crate::{to_py, SceneError, ShapeError};

pub(crate) fn partial_dict<'py>(py: Python<'py>, image: dimage::PartialImage) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let r = image.rect;
    let (h, w) = (r.height() as usize, r.width() as usize);
    d.set_item("rect", (r.x0, r.y0, r.x1, r.y1))?;
    d.set_item("bbox", image.bbox.map(|b| (b.x0, b.y0, b.x1, b.y1)))?;
    match image.data {
        PartialData::Color(c) => {
            d.set_item("kind", "color")?;
            d.set_item("rgba", c.into_pyarray(py).reshape([h, w, 4])?)?;
        }
        PartialData::Scalar { value, count } => {
            d.set_item("kind", "scalar")?;
            d.set_item("value", value.into_pyarray(py).reshape([h, w])?)?;
            d.set_item("count", count.into_pyarray(py).reshape([h, w])?)?;
        }
    }
    Ok(d)
}

/// Apply a projection's colour map to its final (value, count) image:
/// returns (rgba H×W×4 premultiplied, scalar H×W with NaN where nothing was hit).
#[pyfunction]
#[pyo3(signature = (method, value, count, tf, table_size=1024))]
pub(crate) fn finish_projection<'py>(
    py: Python<'py>,
    method: &str,
    value: PyReadonlyArray2<'py, f32>,
    count: PyReadonlyArray2<'py, u32>,
    tf: TfArg,
    table_size: usize,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let m = method_of(method)?;
    let table = table_of(&tf, table_size, 1.0)?;
    let shape = value.shape().to_vec();
    if count.shape() != shape.as_slice() {
        return Err(ShapeError::new_err("value and count images differ in shape"));
    }
    let v = value.as_array().as_standard_layout().into_owned();
    let c = count.as_array().as_standard_layout().into_owned();
    let (vs, cs) = (v.as_slice().unwrap(), c.as_slice().unwrap());
    let (rgba, scalar) = py.detach(|| dimage::finish_projection(m, vs, cs, &table));
    Ok((
        rgba.into_pyarray(py).reshape([shape[0], shape[1], 4])?.into_any(),
        scalar.into_pyarray(py).reshape([shape[0], shape[1]])?.into_any(),
    ))
}

pub(crate) fn contiguous_f32<'a>(a: &'a PyReadonlyArray3<'_, f32>, what: &str) -> PyResult<&'a [f32]> {
    a.as_slice().map_err(|_| ShapeError::new_err(format!("{what} must be C-contiguous")))
}

/// Premultiplied RGBA (H×W×4 float32) over an opaque background to H×W×3 uint8.
#[pyfunction]
pub(crate) fn to_rgb8<'py>(py: Python<'py>, rgba: PyReadonlyArray3<'py, f32>, background: (f32, f32, f32)) -> PyResult<Bound<'py, PyAny>> {
    let shape = rgba.shape().to_vec();
    if shape[2] != 4 {
        return Err(ShapeError::new_err(format!("expected H×W×4 RGBA, got {shape:?}")));
    }
    let owned;
    let s = match rgba.as_slice() {
        Ok(s) => s,
        Err(_) => {
            owned = rgba.as_array().as_standard_layout().into_owned();
            owned.as_slice().unwrap()
        }
    };
    let out = py.detach(|| dimage::to_rgb8(s, [background.0, background.1, background.2]));
    Ok(out.into_pyarray(py).reshape([shape[0], shape[1], 3])?.into_any())
}

/// Premultiplied RGBA (H×W×4 float32) to straight-alpha H×W×4 uint8.
#[pyfunction]
pub(crate) fn to_rgba8<'py>(py: Python<'py>, rgba: PyReadonlyArray3<'py, f32>) -> PyResult<Bound<'py, PyAny>> {
    let shape = rgba.shape().to_vec();
    if shape[2] != 4 {
        return Err(ShapeError::new_err(format!("expected H×W×4 RGBA, got {shape:?}")));
    }
    let v = rgba.as_array().as_standard_layout().into_owned();
    let s = v.as_slice().unwrap();
    let out = py.detach(|| dimage::to_rgba8(s));
    Ok(out.into_pyarray(py).reshape([shape[0], shape[1], 4])?.into_any())
}

/// Encode an H×W×C uint8 image (C = 1, 3 or 4) as PNG bytes.
#[pyfunction]
#[pyo3(signature = (pixels, fast=true))]
pub(crate) fn encode_png<'py>(py: Python<'py>, pixels: PyReadonlyArray3<'py, u8>, fast: bool) -> PyResult<Bound<'py, pyo3::types::PyBytes>> {
    let shape = pixels.shape().to_vec();
    let v = pixels.as_array().as_standard_layout().into_owned();
    let s = v.as_slice().unwrap();
    let data = py
        .detach(|| dimage::encode_png(s, shape[1] as u32, shape[0] as u32, shape[2] as u8, fast))
        .map_err(to_py)?;
    Ok(pyo3::types::PyBytes::new(py, &data))
}

/// Decode an 8-bit PNG to an H×W×C uint8 array (checksums verified).
#[pyfunction]
pub(crate) fn decode_png<'py>(py: Python<'py>, data: &[u8]) -> PyResult<Bound<'py, PyAny>> {
    let (px, w, h, c) = py.detach(|| dimage::decode_png(data)).map_err(to_py)?;
    Ok(px.into_pyarray(py).reshape([h as usize, w as usize, c as usize])?.into_any())
}

/// Byte-shuffle `src` (elements of `elem` bytes) into `dst`, or undo it (`inverse`).
#[pyfunction]
pub(crate) fn byte_shuffle(
    py: Python<'_>,
    src: numpy::PyReadonlyArray1<'_, u8>,
    elem: usize,
    mut dst: numpy::PyReadwriteArray1<'_, u8>,
    inverse: bool,
) -> PyResult<()> {
    let s = src.as_slice().map_err(|_| ShapeError::new_err("shuffle input must be contiguous"))?;
    let d = dst.as_slice_mut().map_err(|_| ShapeError::new_err("shuffle output must be contiguous"))?;
    py.detach(|| if inverse { dimage::shuffle::unshuffle(s, elem, d) } else { dimage::shuffle::shuffle(s, elem, d) })
        .map_err(to_py)
}

/// `over` of premultiplied RGBA `src` (covering `src_rect`) into `dst` (covering
/// `dst_rect`), in place, on the overlap; `src_in_front` says which is nearer.
#[pyfunction]
pub(crate) fn blend_color(
    py: Python<'_>,
    mut dst: PyReadwriteArray3<'_, f32>,
    dst_rect: (u32, u32, u32, u32),
    src: PyReadonlyArray3<'_, f32>,
    src_rect: (u32, u32, u32, u32),
    src_in_front: bool,
) -> PyResult<()> {
    let s = contiguous_f32(&src, "source image")?;
    let d = dst.as_slice_mut().map_err(|_| ShapeError::new_err("destination image must be C-contiguous"))?;
    py.detach(|| dimage::blend_color_rect(d, rect_of(dst_rect), s, rect_of(src_rect), src_in_front))
        .map_err(to_py)
}

/// Max / min / sum (`blend`) of a scalar partial image into another, in place, on the overlap.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
pub(crate) fn blend_scalar(
    py: Python<'_>,
    mut dst_value: numpy::PyReadwriteArrayDyn<'_, f32>,
    mut dst_count: numpy::PyReadwriteArrayDyn<'_, u32>,
    dst_rect: (u32, u32, u32, u32),
    src_value: numpy::PyReadonlyArrayDyn<'_, f32>,
    src_count: numpy::PyReadonlyArrayDyn<'_, u32>,
    src_rect: (u32, u32, u32, u32),
    blend: &str,
) -> PyResult<()> {
    let b = match blend {
        "max" => Blend::Max,
        "min" => Blend::Min,
        "sum" => Blend::Sum,
        other => return Err(SceneError::new_err(format!("unknown scalar blend {other:?} (max, min, sum)"))),
    };
    let err = |w: &str| ShapeError::new_err(format!("{w} must be C-contiguous"));
    let sv = src_value.as_slice().map_err(|_| err("source value"))?;
    let sc = src_count.as_slice().map_err(|_| err("source count"))?;
    let dv = dst_value.as_slice_mut().map_err(|_| err("destination value"))?;
    let dc = dst_count.as_slice_mut().map_err(|_| err("destination count"))?;
    py.detach(|| dimage::blend_scalar_rect(dv, dc, rect_of(dst_rect), sv, sc, rect_of(src_rect), b))
        .map_err(to_py)
}

/// Bounding rectangle `(x0, y0, x1, y1)` of the non-empty pixels of an RGBA image
/// (H×W×4, by alpha) or of a count image (H×W), in the array's own pixel
/// coordinates; None when every pixel is empty.
#[pyfunction]
pub(crate) fn content_bbox(py: Python<'_>, image: &Bound<'_, PyAny>) -> PyResult<Option<(u32, u32, u32, u32)>> {
    let r = if let Ok(rgba) = image.extract::<PyReadonlyArray3<'_, f32>>() {
        let width = rgba.shape()[1];
        if rgba.shape()[2] != 4 {
            return Err(ShapeError::new_err(format!("an RGBA image has 4 channels, got {}", rgba.shape()[2])));
        }
        let s = contiguous_f32(&rgba, "image")?;
        py.detach(|| dimage::bbox::color_bbox(s, width))
    } else {
        let count: PyReadonlyArray2<'_, u32> = image.extract().map_err(|_| {
            ShapeError::new_err("content_bbox takes an H×W×4 float32 RGBA image or an H×W uint32 count image")
        })?;
        let width = count.shape()[1];
        let s = count.as_slice().map_err(|_| ShapeError::new_err("count image must be C-contiguous"))?;
        py.detach(|| dimage::bbox::count_bbox(s, width))
    };
    Ok(r.map(|b| (b.x0, b.y0, b.x1, b.y1)))
}

/// Run-length code of the empty / non-empty pixels of an RGBA image (by alpha)
/// or of a count image: returns (runs uint32, number of non-empty pixels).
#[pyfunction]
pub(crate) fn runs_of<'py>(py: Python<'py>, image: &Bound<'py, PyAny>) -> PyResult<(Bound<'py, PyArray1<u32>>, usize)> {
    if let Ok(rgba) = image.extract::<PyReadonlyArray3<'py, f32>>() {
        let s = contiguous_f32(&rgba, "image")?;
        let r = py.detach(|| sparse::color_runs(s));
        return Ok((r.runs.into_pyarray(py), r.full));
    }
    let count: numpy::PyReadonlyArrayDyn<'py, u32> = image.extract()?;
    let s = count.as_slice().map_err(|_| ShapeError::new_err("count image must be C-contiguous"))?;
    let r = py.detach(|| sparse::count_runs(s));
    Ok((r.runs.into_pyarray(py), r.full))
}

/// Screen rectangle (x0, y0, x1, y1) covering a box in an image, grown by
/// one pixel, or the whole image when the eye is inside or behind its near side.
/// The box is in the index frame of a volume oriented by `direction` with
/// voxel (0, 0, 0) at `origin` (a world box without them).
#[pyfunction]
#[pyo3(signature = (camera, width, height, lo, hi, direction=None, origin=(0.0, 0.0, 0.0)))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn box_rect(
    camera: CameraArg,
    width: u32,
    height: u32,
    lo: (f64, f64, f64),
    hi: (f64, f64, f64),
    direction: Option<[[f64; 3]; 3]>,
    origin: (f64, f64, f64),
) -> PyResult<(u32, u32, u32, u32)> {
    let mut params = RenderParams::new(camera_of(&camera)?, width, height);
    params.direction = direction;
    let frame = params.ray_frame([origin.0, origin.1, origin.2]).map_err(to_py)?;
    let (mut x0, mut y0, mut x1, mut y1) = (f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
    for n in 0..8 {
        let p = Vec3::new(
            if n & 1 == 0 { lo.0 } else { hi.0 },
            if n & 2 == 0 { lo.1 } else { hi.1 },
            if n & 4 == 0 { lo.2 } else { hi.2 },
        );
        if !frame.orthographic && frame.depth(p) <= 0.0 {
            return Ok((0, 0, width, height));
        }
        match frame.project(p) {
            Some((x, y)) => {
                x0 = x0.min(x);
                y0 = y0.min(y);
                x1 = x1.max(x);
                y1 = y1.max(y);
            }
            None => return Ok((0, 0, width, height)),
        }
    }
    let clamp = |v: f64, n: u32| v.max(0.0).min(n as f64) as u32;
    let r = (
        clamp((x0 - 1.0).floor(), width),
        clamp((y0 - 1.0).floor(), height),
        clamp((x1 + 1.0).ceil(), width),
        clamp((y1 + 1.0).ceil(), height),
    );
    Ok(if r.0 >= r.2 || r.1 >= r.3 { (0, 0, 0, 0) } else { r })
}

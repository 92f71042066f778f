//! Arguments from Python: the camera 5-tuple, transfer-function points,
//! method names and rectangles, checked and turned into core values.

use pyo3::prelude::*;

use diaphane_core::geom::Vec3;
use diaphane_core::image::Rect;
use diaphane_core::scene::camera::{Camera, Projection};
use diaphane_core::scene::methods::{Method, METHODS};
use diaphane_core::scene::transfer::{Table, TransferFunction};

use crate::{to_py, SceneError};

pub(crate) type CameraArg = ((f64, f64, f64), (f64, f64, f64), (f64, f64, f64), String, f64);

pub(crate) fn camera_of(c: &CameraArg) -> PyResult<Camera> {
    let v = |t: (f64, f64, f64)| Vec3::new(t.0, t.1, t.2);
    let projection = match c.3.as_str() {
        "perspective" => Projection::Perspective { fov_deg: c.4 },
        "orthographic" => Projection::Orthographic { view_height: c.4 },
        p => return Err(SceneError::new_err(format!("unknown projection {p:?} (perspective, orthographic)"))),
    };
    let cam = Camera { position: v(c.0), focal_point: v(c.1), view_up: v(c.2), projection };
    cam.validate().map_err(to_py)?;
    Ok(cam)
}

pub(crate) type TfArg = (Vec<(f64, f32, f32, f32)>, Vec<(f64, f32)>, (f64, f64));

pub(crate) fn table_of(tf: &TfArg, size: usize, step: f64) -> PyResult<Table> {
    let t = TransferFunction {
        colors: tf.0.iter().map(|&(v, r, g, b)| (v, [r, g, b])).collect(),
        opacities: tf.1.clone(),
        domain: tf.2,
    };
    t.bake(size, step).map_err(to_py)
}

pub(crate) fn method_of(name: &str) -> PyResult<Method> {
    Method::from_name(name).ok_or_else(|| {
        let names: Vec<&str> = METHODS.iter().map(|m| m.name).collect();
        SceneError::new_err(format!("unknown render method {name:?}; choose one of {}", names.join(", ")))
    })
}

pub(crate) fn rect_of(r: (u32, u32, u32, u32)) -> Rect {
    Rect::new(r.0, r.1, r.2, r.3)
}

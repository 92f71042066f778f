//! diaphane._native: thin PyO3 bindings over diaphane-core.
//!
//! Nothing here loops over pixels or voxels; it converts arguments, releases
//! the GIL around every heavy call (`py.detach`), and keeps Ctrl-C working by
//! rendering on a helper thread while this thread polls for signals.  One
//! module per concern: the volume handle, arguments, the backend table and
//! `render`, the GPU row, image kernels, registries.

mod args;
mod backends;
mod channels;
mod gpu;
mod handle;
mod hostcpu;
mod images;
mod mesh;
mod preint;
mod registry;
mod run;

use pyo3::prelude::*;

use diaphane_core::Error;

pyo3::import_exception!(diaphane.errors, SceneError);
pyo3::import_exception!(diaphane.errors, ShapeError);
pyo3::import_exception!(diaphane.errors, RenderCancelled);
pyo3::import_exception!(diaphane.errors, DiaphaneError);
pyo3::import_exception!(diaphane.errors, GpuUnavailable);

pub(crate) fn to_py(e: Error) -> PyErr {
    match e {
        Error::InvalidArgument(m) => SceneError::new_err(m),
        Error::Shape(m) => ShapeError::new_err(m),
        Error::Cancelled => RenderCancelled::new_err("render cancelled"),
        Error::Encode(m) => DiaphaneError::new_err(m),
    }
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<handle::VolumeHandle>()?;
    m.add_class::<mesh::MeshHandle>()?;
    m.add_function(wrap_pyfunction!(mesh::render_mesh, m)?)?;
    m.add_function(wrap_pyfunction!(backends::backends, m)?)?;
    m.add_function(wrap_pyfunction!(backends::render, m)?)?;
    m.add_function(wrap_pyfunction!(images::finish_projection, m)?)?;
    m.add_function(wrap_pyfunction!(images::to_rgb8, m)?)?;
    m.add_function(wrap_pyfunction!(images::to_rgba8, m)?)?;
    m.add_function(wrap_pyfunction!(images::encode_png, m)?)?;
    m.add_function(wrap_pyfunction!(images::decode_png, m)?)?;
    m.add_function(wrap_pyfunction!(images::byte_shuffle, m)?)?;
    m.add_function(wrap_pyfunction!(images::blend_color, m)?)?;
    m.add_function(wrap_pyfunction!(images::blend_scalar, m)?)?;
    m.add_function(wrap_pyfunction!(images::runs_of, m)?)?;
    m.add_function(wrap_pyfunction!(images::content_bbox, m)?)?;
    m.add_function(wrap_pyfunction!(registry::methods, m)?)?;
    m.add_function(wrap_pyfunction!(images::box_rect, m)?)?;
    m.add_function(wrap_pyfunction!(registry::bake_table, m)?)?;
    m.add_function(wrap_pyfunction!(registry::threads_default, m)?)?;
    m.add("TABLE_SIZE", diaphane_core::scene::transfer::DEFAULT_TABLE_SIZE)?;
    m.add("MAX_SAMPLES_PER_RAY", diaphane_core::cpu::MAX_SAMPLES_PER_RAY)?;
    m.add_function(wrap_pyfunction!(registry::isa, m)?)?;
    m.add_function(wrap_pyfunction!(hostcpu::cpu_features, m)?)?;
    m.add_function(wrap_pyfunction!(gpu::gpu_info, m)?)?;
    m.add_function(wrap_pyfunction!(gpu::gpu_adapters, m)?)?;
    Ok(())
}

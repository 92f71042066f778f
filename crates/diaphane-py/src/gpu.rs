//! The GPU backend's row of the table: one device per process (opened on
//! first use), its description for Python, and rendering a handle's brick.

use std::sync::{Mutex, OnceLock};
use std::time::Instant;

use pyo3::prelude::*;
use pyo3::types::PyDict;

use diaphane_core::backend::{Control, RenderParams};
use diaphane_core::grid::volume::{Brick, IndexBox, StridedView};
use diaphane_core::image as dimage;
use diaphane_core::scene::transfer::Table;

use crate::backends::Request;
use crate::handle::{with_view, VolumeHandle};
use crate::images::partial_dict;
use crate::run::run_interruptible;
use crate::{DiaphaneError, GpuUnavailable, RenderCancelled, SceneError};

static GPU: OnceLock<Mutex<std::result::Result<diaphane_gpu::Gpu, String>>> = OnceLock::new();

pub(crate) fn gpu() -> &'static Mutex<std::result::Result<diaphane_gpu::Gpu, String>> {
    GPU.get_or_init(|| Mutex::new(diaphane_gpu::Gpu::new().map_err(|e| e.to_string())))
}

pub(crate) fn gpu_err(e: diaphane_gpu::GpuError) -> PyErr {
    match e {
        diaphane_gpu::GpuError::NoAdapter(m) | diaphane_gpu::GpuError::Device(m) => GpuUnavailable::new_err(m),
        diaphane_gpu::GpuError::Cancelled => RenderCancelled::new_err("render cancelled"),
        other => DiaphaneError::new_err(other.to_string()),
    }
}

/// The GPU adapter (name, backend, device type, capabilities), or raise
/// GpuUnavailable with the reason.
#[pyfunction]
pub(crate) fn gpu_info<'py>(py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
    let g = py.detach(|| gpu().lock().unwrap_or_else(|p| p.into_inner()).as_ref().map(|g| g.summary.clone()).map_err(|e| e.clone()));
    let s = g.map_err(GpuUnavailable::new_err)?;
    let d = PyDict::new(py);
    d.set_item("name", s.name)?;
    d.set_item("backend", s.backend)?;
    d.set_item("device_type", s.device_type)?;
    d.set_item("is_cpu", s.is_cpu)?;
    d.set_item("max_texture_3d", s.max_texture_3d)?;
    d.set_item("float32_filterable", s.float32_filterable)?;
    d.set_item("norm16_filterable", s.norm16_filterable)?;
    d.set_item("timestamps", s.timestamps)?;
    Ok(d)
}

pub(crate) fn format_of(name: Option<&str>) -> PyResult<Option<diaphane_gpu::Format>> {
    use diaphane_gpu::Format::*;
    Ok(match name {
        None => None,
        Some("r8unorm") => Some(R8Unorm),
        Some("r16unorm") => Some(R16Unorm),
        Some("r16snorm") => Some(R16Snorm),
        Some("r32float") => Some(R32Float),
        Some(other) => {
            return Err(SceneError::new_err(format!(
                "unknown GPU texture format {other:?} (r8unorm, r16unorm, r16snorm, r32float)"
            )))
        }
    })
}

#[allow(clippy::too_many_arguments)]
fn gpu_render<T: diaphane_gpu::GpuVoxel>(
    volume: &VolumeHandle,
    view: StridedView<'_, T>,
    owned: IndexBox,
    table: &Table,
    params: &RenderParams,
    opts: &diaphane_gpu::GpuOptions,
    control: &Control,
) -> std::result::Result<(dimage::PartialImage, diaphane_gpu::GpuStats), diaphane_gpu::GpuError> {
    let brick = Brick::new(view, volume.grid, volume.stored_lo, owned)
        .map_err(|e| diaphane_gpu::GpuError::Invalid(e.to_string()))?;
    let guard = gpu().lock().unwrap_or_else(|p| p.into_inner());
    let g = guard.as_ref().map_err(|e| diaphane_gpu::GpuError::NoAdapter(e.clone()))?;
    let key = (opts.budget, opts.format);
    let mut slot = volume.gpu.lock().unwrap_or_else(|p| p.into_inner());
    let fresh = !matches!(slot.as_ref(), Some((k, _)) if *k == key);
    if fresh {
        *slot = Some((key, diaphane_gpu::GpuVolume::new(g, &brick, opts)?));
    }
    let (_, gv) = slot.as_mut().expect("just set");
    gv.render(g, &brick, table, params, control)
}

/// The GPU row of the backend table: the handle's brick through wgpu, on a
/// helper thread polled for Ctrl-C (the GPU checks the cancel flag between passes).
pub(crate) fn render<'py>(py: Python<'py>, req: &Request<'_, 'py>) -> PyResult<Bound<'py, PyDict>> {
    if !req.params.clip_planes.is_empty() {
        return Err(SceneError::new_err("clip planes are not available on the GPU backend yet; render them with renderer='cpu'"));
    }
    let opts = diaphane_gpu::GpuOptions { budget: req.gpu_budget, format: format_of(req.gpu_format)? };
    let control = Control::default();
    let start = Instant::now();
    let (volume, owned, table, params) = (req.volume, req.owned, req.table, req.params);
    let work = || with_view!(volume, v => gpu_render(volume, v, owned, table, params, &opts, &control));
    let (image, st) = run_interruptible(py, &control, None, None, work)?.map_err(gpu_err)?;
    let d = partial_dict(py, image)?;
    d.set_item("samples", st.samples)?;
    d.set_item("rays", 0u64)?;
    d.set_item("tiles", 0u64)?;
    d.set_item("workers", Vec::<(u64, f64, f64, f64)>::new())?;
    d.set_item("loop_seconds", st.gpu_seconds)?;
    d.set_item("seconds", start.elapsed().as_secs_f64())?;
    d.set_item("built_macrocells", st.uploads > 0)?;
    d.set_item("classified", st.uploads > 0)?;
    let g = PyDict::new(py);
    g.set_item("gpu_seconds", st.gpu_seconds)?;
    g.set_item("samples", st.samples)?;
    g.set_item("timed_with", st.timed_with)?;
    g.set_item("upload_seconds", st.upload_seconds)?;
    g.set_item("uploads", st.uploads)?;
    g.set_item("evictions", st.evictions)?;
    g.set_item("bricks", st.bricks)?;
    g.set_item("passes", st.passes)?;
    g.set_item("format", st.format)?;
    g.set_item("manual_filtering", st.manual_filtering)?;
    g.set_item("bytes_in_use", st.bytes_in_use)?;
    g.set_item("peak_bytes", st.peak_bytes)?;
    d.set_item("gpu", g)?;
    Ok(d)
}

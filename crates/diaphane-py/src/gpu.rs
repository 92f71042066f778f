//! The GPU rows of the backend table (`gpu`: ray casting, `gpu-slices`:
//! view-aligned slicing): one device per adapter index, opened on first use and
//! kept for the process, its description for Python, and rendering a handle's
//! brick.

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

type Device = Mutex<std::result::Result<diaphane_gpu::Gpu, String>>;

/// What a handle's GPU volume was planned for: budget, format, adapter index.
pub(crate) type GpuKey = (Option<u64>, Option<diaphane_gpu::Format>, usize, Option<(usize, usize)>);

static GPUS: OnceLock<Mutex<Vec<(usize, &'static Device)>>> = OnceLock::new();

/// The device of adapter `index` (opened once per process; a failure is kept
/// and reported again).
pub(crate) fn gpu(index: Option<usize>) -> &'static Device {
    let i = index.unwrap_or(0);
    let mut all = GPUS.get_or_init(Default::default).lock().unwrap_or_else(|p| p.into_inner());
    if let Some((_, d)) = all.iter().find(|(k, _)| *k == i) {
        return d;
    }
    let d: &'static Device = Box::leak(Box::new(Mutex::new(diaphane_gpu::Gpu::open(index).map_err(|e| e.to_string()))));
    all.push((i, d));
    d
}

pub(crate) fn gpu_err(e: diaphane_gpu::GpuError) -> PyErr {
    match e {
        diaphane_gpu::GpuError::NoAdapter(m) | diaphane_gpu::GpuError::Device(m) => GpuUnavailable::new_err(m),
        diaphane_gpu::GpuError::Cancelled => RenderCancelled::new_err("render cancelled"),
        other => DiaphaneError::new_err(other.to_string()),
    }
}

/// The GPU adapter `device` (default: the first; name, backend, device type,
/// capabilities), or raise GpuUnavailable with the reason.
#[pyfunction]
#[pyo3(signature = (device=None))]
pub(crate) fn gpu_info<'py>(py: Python<'py>, device: Option<usize>) -> PyResult<Bound<'py, PyDict>> {
    let g = py.detach(|| {
        gpu(device).lock().unwrap_or_else(|p| p.into_inner()).as_ref().map(|g| g.summary.clone()).map_err(|e| e.clone())
    });
    let s = g.map_err(GpuUnavailable::new_err)?;
    let d = PyDict::new(py);
    d.set_item("index", s.index)?;
    d.set_item("name", s.name)?;
    d.set_item("backend", s.backend)?;
    d.set_item("device_type", s.device_type)?;
    d.set_item("is_cpu", s.is_cpu)?;
    d.set_item("max_texture_3d", s.max_texture_3d)?;
    d.set_item("float32_filterable", s.float32_filterable)?;
    d.set_item("norm16_filterable", s.norm16_filterable)?;
    d.set_item("float32_blendable", s.float32_blendable)?;
    d.set_item("timestamps", s.timestamps)?;
    Ok(d)
}

/// The GPU adapters there are, in `--gpu-device` order.
#[pyfunction]
pub(crate) fn gpu_adapters(py: Python<'_>) -> Vec<String> {
    py.detach(diaphane_gpu::adapters)
}

pub(crate) fn format_of(name: Option<&str>) -> PyResult<Option<diaphane_gpu::Format>> {
    match name {
        None => Ok(None),
        Some(n) => diaphane_gpu::Format::from_name(n).map(Some).ok_or_else(|| {
            SceneError::new_err(format!("unknown GPU texture format {n:?} (r8unorm, r16unorm, r16snorm, r32float)"))
        }),
    }
}

/// Which technique a GPU row renders with.
#[derive(Clone, Copy)]
enum Technique {
    RayCast,
    Slices,
}

#[allow(clippy::too_many_arguments)]
fn gpu_render<T: diaphane_gpu::GpuVoxel>(
    volume: &VolumeHandle,
    view: StridedView<'_, T>,
    owned: IndexBox,
    table: &Table,
    preint: Option<&diaphane_core::scene::preint::PreTable>,
    params: &RenderParams,
    opts: &diaphane_gpu::GpuOptions,
    device: Option<usize>,
    technique: Technique,
    control: &Control,
) -> std::result::Result<(dimage::PartialImage, diaphane_gpu::GpuStats), diaphane_gpu::GpuError> {
    let brick = Brick::new(view, volume.grid, volume.stored_lo, owned)
        .map_err(|e| diaphane_gpu::GpuError::Invalid(e.to_string()))?;
    let guard = gpu(device).lock().unwrap_or_else(|p| p.into_inner());
    let g = guard.as_ref().map_err(|e| diaphane_gpu::GpuError::NoAdapter(e.clone()))?;
    let key: GpuKey = (opts.budget, opts.format, g.summary.index, opts.ghosts);
    let mut slot = volume.gpu.lock().unwrap_or_else(|p| p.into_inner());
    let fresh = !matches!(slot.as_ref(), Some((k, _)) if *k == key);
    if fresh {
        *slot = None; // the old plan's device memory goes before the new one is made
        *slot = Some((key, diaphane_gpu::GpuVolume::new(g, &brick, opts)?));
    }
    let (_, gv) = slot.as_mut().expect("just set");
    match technique {
        Technique::RayCast => gv.render(g, &brick, table, preint, params, control),
        Technique::Slices => gv.render_slices(g, &brick, table, params, control),
    }
}

fn render_with<'py>(py: Python<'py>, req: &Request<'_, 'py>, technique: Technique) -> PyResult<Bound<'py, PyDict>> {
    // pre-integration reads each segment's back sample from ⌈step⌉ + 1 ghost planes
    let ghosts = req.params.preintegrated.then(|| diaphane_core::scene::preint::ghost_layers(req.params.step, true));
    let opts = diaphane_gpu::GpuOptions { budget: req.gpu_budget, format: format_of(req.gpu_format)?, ghosts };
    let control = Control::default();
    let start = Instant::now();
    let (volume, owned, table, params, device) = (req.volume, req.owned, req.table, req.params, req.gpu_device);
    let preint = req.preint.as_deref();
    let work = || with_view!(volume, v => gpu_render(volume, v, owned, table, preint, params, &opts, device, technique, &control));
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
    g.set_item("dispatch_seconds", st.dispatch_seconds)?;
    g.set_item("readback_seconds", st.readback_seconds)?;
    g.set_item("uploads", st.uploads)?;
    g.set_item("evictions", st.evictions)?;
    g.set_item("bricks", st.bricks)?;
    g.set_item("passes", st.passes)?;
    g.set_item("format", st.format)?;
    g.set_item("manual_filtering", st.manual_filtering)?;
    g.set_item("bytes_in_use", st.bytes_in_use)?;
    g.set_item("peak_bytes", st.peak_bytes)?;
    g.set_item("frame_allocations", st.frame_allocations)?;
    g.set_item("device", device.unwrap_or(0))?;
    d.set_item("gpu", g)?;
    Ok(d)
}

/// The `gpu` row: ray casting through wgpu, on a helper thread polled for
/// Ctrl-C (the GPU checks the cancel flag between passes).
pub(crate) fn render<'py>(py: Python<'py>, req: &Request<'_, 'py>) -> PyResult<Bound<'py, PyDict>> {
    render_with(py, req, Technique::RayCast)
}

/// The `gpu-slices` row: view-aligned texture slicing on the same bricks.
pub(crate) fn render_slices<'py>(py: Python<'py>, req: &Request<'_, 'py>) -> PyResult<Bound<'py, PyDict>> {
    render_with(py, req, Technique::Slices)
}

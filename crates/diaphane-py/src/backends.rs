//! `render`: the scene from Python's arguments, then one table of backends.
//!
//! Every backend takes the same backend-neutral request (the handle's brick,
//! the baked table, `RenderParams`, the image rectangle) and returns the same
//! partial image and statistics as a dict; Python's `render/backends.py`
//! table names the same rows (`backends()` lists them, and a test checks the
//! two agree).  A long render of any backend can be stopped with Ctrl-C.

use std::sync::Arc;
use std::time::Instant;

use pyo3::prelude::*;
use pyo3::types::PyDict;

use diaphane_core::backend::{Control, Prepared, RenderParams};
use diaphane_core::cpu;
use diaphane_core::grid::volume::{Brick, IndexBox};
use diaphane_core::image::Rect;
use diaphane_core::scene::preint::PreTable;
use diaphane_core::scene::shading::Shading;
use diaphane_core::scene::transfer::Table;
use diaphane_core::Error;

use crate::args::{camera_of, method_of, rect_of, table_of, CameraArg, TfArg};
use crate::channels::{ChannelArg, ChannelSpec};
use crate::gpu;
use crate::handle::{with_view, VolumeHandle};
use crate::images::partial_dict;
use crate::run::{pool, run_interruptible};
use crate::{to_py, SceneError};

/// One render request, as every backend receives it.
pub(crate) struct Request<'a, 'py> {
    pub volume: &'a VolumeHandle,
    pub owned: IndexBox,
    pub table: &'a Table,
    pub params: &'a RenderParams,
    pub threads: Option<usize>,
    pub progress: Option<&'a Bound<'py, PyAny>>,
    pub gpu_budget: Option<u64>,
    pub gpu_format: Option<&'a str>,
    pub brick_budget: Option<u64>,
    /// The pre-integrated table when `params.preintegrated`.
    pub preint: Option<Arc<PreTable>>,
    /// Several channels or labels (the CPU only).
    pub channels: Option<&'a ChannelSpec>,
    pub gpu_device: Option<usize>,
}

/// Bytes the CPU renderer's bricked copy of a volume (or brick) may take unless
/// told otherwise (`brick_budget=`, or the environment variable
/// `DIAPHANE_BRICK_BUDGET` in bytes): 2 GiB.
const DEFAULT_BRICK_BUDGET: u64 = 2 << 30;

fn brick_budget(asked: Option<u64>) -> u64 {
    asked
        .or_else(|| std::env::var("DIAPHANE_BRICK_BUDGET").ok().and_then(|v| v.trim().parse().ok()))
        .unwrap_or(DEFAULT_BRICK_BUDGET)
}

type RenderFn = for<'a, 'py> fn(Python<'py>, &Request<'a, 'py>) -> PyResult<Bound<'py, PyDict>>;

/// A row of the backend table.
pub(crate) struct Backend {
    pub name: &'static str,
    pub render: RenderFn,
}

pub(crate) static BACKENDS: &[Backend] = &[
    Backend { name: "cpu", render: render_cpu },
    Backend { name: "gpu", render: gpu::render },
    Backend { name: "gpu-slices", render: gpu::render_slices },
];

/// The names of the backends, in table order.
#[pyfunction]
pub(crate) fn backends() -> Vec<&'static str> {
    BACKENDS.iter().map(|b| b.name).collect()
}

/// `owned=`: the owned voxel box, `((x0, x1), (y0, y1), (z0, z1))`.
type OwnedArg = ((usize, usize), (usize, usize), (usize, usize));
/// `crop=`: the world-space box kept, `((x0, y0, z0), (x1, y1, z1))`.
type CropArg = ((f64, f64, f64), (f64, f64, f64));

/// Render the handle's brick (or the whole volume) into a rectangle of the image.
///
/// Returns a dict with `rect`, `kind` ("color" or "scalar"), the pixel arrays
/// (`rgba` H×W×4 premultiplied, or `value` and `count` H×W), `bbox` of the
/// non-empty pixels (or None), `samples`, `rays` and `seconds`.
#[pyfunction]
#[pyo3(signature = (volume, camera, width, height, tf, *, rect=None, owned=None, step=0.5,
    method="composite", shading=None, early_termination=Some(0.99), crop=None, clip_planes=None, tile=None,
    threads=None, table_size=1024, skipping=true, progress=None, renderer="cpu", gpu_budget=None, gpu_format=None,
    direction=None, channels=None, opacity_unit=None, gpu_device=None, brick_budget=None, jitter=false,
    preintegrated=false))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn render<'py>(
    py: Python<'py>,
    volume: &VolumeHandle,
    camera: CameraArg,
    width: u32,
    height: u32,
    tf: TfArg,
    rect: Option<(u32, u32, u32, u32)>,
    owned: Option<OwnedArg>,
    step: f64,
    method: &str,
    shading: Option<(f32, f32, f32, f32)>,
    early_termination: Option<f32>,
    crop: Option<CropArg>,
    clip_planes: Option<Vec<([f64; 3], [f64; 3])>>,
    tile: Option<(u32, u32)>,
    threads: Option<usize>,
    table_size: usize,
    skipping: bool,
    progress: Option<Bound<'py, PyAny>>,
    renderer: &str,
    gpu_budget: Option<u64>,
    gpu_format: Option<&str>,
    direction: Option<[[f64; 3]; 3]>,
    channels: Option<Vec<ChannelArg>>,
    opacity_unit: Option<f64>,
    gpu_device: Option<usize>,
    brick_budget: Option<u64>,
    jitter: bool,
    preintegrated: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let backend = BACKENDS.iter().find(|b| b.name == renderer).ok_or_else(|| {
        SceneError::new_err(format!("renderer must be one of {}, got {renderer:?}", backends().join(", ")))
    })?;
    let cam = camera_of(&camera)?;
    let method = method_of(method)?;
    if !(step > 0.0 && step.is_finite()) {
        return Err(SceneError::new_err(format!("step must be a positive number of voxel spacings, got {step}")));
    }
    // opacity is given per `opacity_unit` world units (a pyramid level keeps level 0's
    // min(spacing), DESIGN §6); by default per min(spacing) of this grid, i.e. per `step`
    let ratio = match opacity_unit {
        None => step,
        Some(u) if u > 0.0 && u.is_finite() => step * volume.grid.min_spacing() / u,
        Some(u) => return Err(SceneError::new_err(format!("opacity_unit must be a positive length, got {u}"))),
    };
    let table = table_of(&tf, table_size, ratio)?;
    let mut params = RenderParams::new(cam, width, height);
    params.rect = rect.map(rect_of).unwrap_or(Rect::new(0, 0, width, height));
    params.step = step;
    params.method = method;
    params.shading = shading.map(|s| Shading { ambient: s.0, diffuse: s.1, specular: s.2, shininess: s.3 });
    params.early_termination = early_termination;
    params.crop = crop.map(|(lo, hi)| ([lo.0, lo.1, lo.2], [hi.0, hi.1, hi.2]));
    params.clip_planes = clip_planes.unwrap_or_default();
    params.tile = tile.map(|t| [t.0, t.1]);
    params.skipping = skipping;
    params.jitter = jitter;
    params.preintegrated = preintegrated;
    if let Some(d) = &direction {
        diaphane_core::scene::orientation::validate_direction(d).map_err(to_py)?;
    }
    params.direction = direction;
    let owned = match owned {
        Some(((x0, x1), (y0, y1), (z0, z1))) => IndexBox::new([x0, y0, z0], [x1, y1, z1]),
        None => {
            let s = volume.stored_lo;
            IndexBox::new(s, [s[0] + volume.shape[0], s[1] + volume.shape[1], s[2] + volume.shape[2]])
        }
    };
    let spec = match channels {
        Some(list) if backend.name != "cpu" => {
            return Err(SceneError::new_err(format!(
                "renderer {}: several channels and labels render on the cpu only ({} channels given)",
                backend.name,
                list.len()
            )))
        }
        Some(list) => Some(ChannelSpec::new(py, list, table_size, ratio, params.shading)?),
        None => None,
    };
    let preint = if preintegrated { Some(crate::preint::preint_table(py, &tf, ratio)?) } else { None };
    let request = Request {
        volume,
        owned,
        table: &table,
        params: &params,
        threads,
        progress: progress.as_ref(),
        gpu_budget,
        gpu_format,
        brick_budget,
        preint,
        channels: spec.as_ref(),
        gpu_device,
    };
    (backend.render)(py, &request)
}

/// The CPU ray caster on a render pool.
fn render_cpu<'py>(py: Python<'py>, req: &Request<'_, 'py>) -> PyResult<Bound<'py, PyDict>> {
    let pool = pool(req.threads)?;
    let control = Control::default();
    let start = Instant::now();
    let (volume, owned, table, params, channels) = (req.volume, req.owned, req.table, req.params, req.channels);
    let cells_ready = volume.cells.get().is_some();
    let budget = brick_budget(req.brick_budget);
    let preint = req.preint.as_deref();
    let work = || -> Result<_, Error> {
        let (classes, classified) = volume.classification(table);
        let (bricked, built_bricks) = volume.bricked(budget);
        // the visible-cell mask from a transfer function's second render on,
        // for what reads it: plain composite samples of one scalar volume
        let reads_mask = params.method == diaphane_core::scene::methods::Method::Composite
            && !params.preintegrated
            && channels.is_none();
        let (visible, built_visible) = match bricked {
            Some(bv) if !classified && reads_mask => volume.visible(bv, table),
            _ => (None, false),
        };
        let prep = Prepared { cells: volume.cells(), table, classes: &classes, bricked, visible: visible.as_deref(), preint };
        with_view!(volume, v => {
            let brick = Brick::new(v, volume.grid, volume.stored_lo, owned)?;
            match channels {
                None => cpu::render(&brick, &prep, params, &control),
                Some(spec) => spec.render(&brick, &prep, params, &control),
            }
            .map(|r| (r, (classified, bricked.is_some(), built_bricks, visible.is_some(), built_visible)))
        })
    };
    let result = run_interruptible(py, &control, req.progress, pool.as_deref(), work)?;
    let seconds = start.elapsed().as_secs_f64();
    let ((image, stats), (classified, bricked, built_bricks, visible, built_visible)) = result.map_err(to_py)?;
    let d = partial_dict(py, image)?;
    d.set_item("samples", stats.samples)?;
    d.set_item("rays", stats.rays)?;
    d.set_item("tiles", stats.tiles)?;
    let prof: Vec<(u64, f64, f64, f64)> = stats
        .workers
        .iter()
        .map(|w| (w.tasks, w.busy_ns as f64 * 1e-9, w.first_ns as f64 * 1e-9, w.last_ns as f64 * 1e-9))
        .collect();
    d.set_item("workers", prof)?;
    d.set_item("loop_seconds", stats.wall_ns as f64 * 1e-9)?;
    d.set_item("seconds", seconds)?;
    d.set_item("built_macrocells", !cells_ready)?;
    d.set_item("classified", classified)?;
    d.set_item("bricked", bricked)?;
    d.set_item("built_bricks", built_bricks)?;
    d.set_item("visible_cells", visible)?;
    d.set_item("built_visible_cells", built_visible)?;
    Ok(d)
}

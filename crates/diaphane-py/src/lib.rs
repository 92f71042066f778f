//! diaphane._native: thin PyO3 bindings over diaphane-core.
//!
//! Nothing here loops over pixels or voxels; it converts arguments, releases
//! the GIL around every heavy call (`py.detach`), and keeps Ctrl-C working by
//! rendering on a helper thread while this thread polls for signals.

use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::sync::{mpsc, Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use numpy::{
    IntoPyArray, PyArray1, PyArrayDescrMethods, PyArrayMethods, PyReadonlyArray2,
    PyReadonlyArray3, PyReadwriteArray3, PyUntypedArray, PyUntypedArrayMethods,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use diaphane_core::camera::{Camera, Projection};
use diaphane_core::geom::Vec3;
use diaphane_core::image::{self as dimage, PartialData, Rect};
use diaphane_core::macrocell::{self, Classification, MacrocellGrid};
use diaphane_core::raycast::{self, Blend, Control, Method, Prepared, RenderParams, Shading, METHODS};
use diaphane_core::transfer::{Table, TransferFunction};
use diaphane_core::volume::{Brick, Grid, IndexBox, StridedView, Voxel};
use diaphane_core::{sparse, Error};

pyo3::import_exception!(diaphane.errors, SceneError);
pyo3::import_exception!(diaphane.errors, ShapeError);
pyo3::import_exception!(diaphane.errors, RenderCancelled);
pyo3::import_exception!(diaphane.errors, DiaphaneError);
pyo3::import_exception!(diaphane.errors, GpuUnavailable);

fn to_py(e: Error) -> PyErr {
    match e {
        Error::InvalidArgument(m) => SceneError::new_err(m),
        Error::Shape(m) => ShapeError::new_err(m),
        Error::Cancelled => RenderCancelled::new_err("render cancelled"),
        Error::Encode(m) => DiaphaneError::new_err(m),
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum DType {
    U8,
    U16,
    I16,
    F32,
}

impl DType {
    fn name(self) -> &'static str {
        match self {
            DType::U8 => "uint8",
            DType::U16 => "uint16",
            DType::I16 => "int16",
            DType::F32 => "float32",
        }
    }
}

/// The voxels of a volume or of one brick of it, read in place from a numpy
/// array, with the macrocell grid and the last classification cached.
#[pyclass(frozen, module = "diaphane._native")]
struct VolumeHandle {
    /// Keeps the array (and so the memory `ptr` points into) alive.
    array: Py<PyAny>,
    ptr: usize,
    shape: [usize; 3],
    strides: [isize; 3],
    dtype: DType,
    grid: Grid,
    stored_lo: [usize; 3],
    cells: OnceLock<MacrocellGrid>,
    classes: Mutex<Option<(u64, Arc<Classification>)>>,
    /// GPU bricks and residency, planned for one (budget, format) choice.
    gpu: Mutex<Option<((Option<u64>, Option<diaphane_gpu::Format>), diaphane_gpu::GpuVolume)>>,
}

macro_rules! with_view {
    ($h:expr, $v:ident => $body:expr) => {{
        // SAFETY: ptr/shape/strides describe the live numpy array held by the handle.
        match $h.dtype {
            DType::U8 => { let $v = unsafe { $h.view::<u8>() }; $body }
            DType::U16 => { let $v = unsafe { $h.view::<u16>() }; $body }
            DType::I16 => { let $v = unsafe { $h.view::<i16>() }; $body }
            DType::F32 => { let $v = unsafe { $h.view::<f32>() }; $body }
        }
    }};
}

impl VolumeHandle {
    /// # Safety
    /// `T` must be the handle's dtype.
    unsafe fn view<T: Voxel>(&self) -> StridedView<'_, T> {
        StridedView::from_raw(self.ptr as *const T, self.shape, self.strides)
    }

    fn cells(&self) -> &MacrocellGrid {
        self.cells.get_or_init(|| with_view!(self, v => MacrocellGrid::build(&v)))
    }

    /// The classification for `table`, and whether it had to be computed.
    fn classification(&self, table: &Table) -> (Arc<Classification>, bool) {
        let key = table.fingerprint();
        let mut guard = self.classes.lock().unwrap_or_else(|p| p.into_inner());
        if let Some((k, c)) = guard.as_ref() {
            if *k == key {
                return (c.clone(), false);
            }
        }
        let c = Arc::new(self.cells().classify(table));
        *guard = Some((key, c.clone()));
        (c, true)
    }
}

#[pymethods]
impl VolumeHandle {
    /// VolumeHandle(array, spacing, origin, stored_lo=(0, 0, 0), domain_dims=None)
    ///
    /// `array` is indexed [z, y, x] and holds the voxels of the stored box whose
    /// low corner is `stored_lo` in a domain of `domain_dims` (x, y, z); by
    /// default the array is the whole domain.
    #[new]
    #[pyo3(signature = (array, spacing, origin, stored_lo=(0, 0, 0), domain_dims=None))]
    fn new(
        array: &Bound<'_, PyAny>,
        spacing: (f64, f64, f64),
        origin: (f64, f64, f64),
        stored_lo: (usize, usize, usize),
        domain_dims: Option<(usize, usize, usize)>,
    ) -> PyResult<Self> {
        let arr = array
            .cast::<PyUntypedArray>()
            .map_err(|_| PyValueError::new_err("volume data must be a numpy array"))?;
        if arr.ndim() != 3 {
            return Err(ShapeError::new_err(format!("volume data must be 3D [z, y, x], got {} dims", arr.ndim())));
        }
        let descr = arr.dtype();
        let dtype = match (descr.kind(), descr.itemsize()) {
            (b'u', 1) => DType::U8,
            (b'u', 2) => DType::U16,
            (b'i', 2) => DType::I16,
            (b'f', 4) => DType::F32,
            (k, s) => {
                return Err(ShapeError::new_err(format!(
                    "unsupported voxel type (kind {:?}, {} bytes): use uint8, uint16, int16 or float32",
                    k as char, s
                )))
            }
        };
        if descr.is_native_byteorder() == Some(false) {
            return Err(ShapeError::new_err("volume data must be in native byte order"));
        }
        if !arr.is_aligned() {
            return Err(ShapeError::new_err("volume data is not aligned for its dtype"));
        }
        let item = descr.itemsize() as isize;
        let (sh, st) = (arr.shape(), arr.strides());
        let mut strides = [0isize; 3];
        for (a, axis) in [2usize, 1, 0].into_iter().enumerate() {
            if st[axis] % item != 0 {
                return Err(ShapeError::new_err("volume strides are not multiples of the item size"));
            }
            strides[a] = st[axis] / item;
        }
        let shape = [sh[2], sh[1], sh[0]];
        let lo = [stored_lo.0, stored_lo.1, stored_lo.2];
        let dims = domain_dims.map(|d| [d.0, d.1, d.2]).unwrap_or(shape);
        let grid = Grid { dims, spacing: [spacing.0, spacing.1, spacing.2], origin: [origin.0, origin.1, origin.2] };
        grid.validate().map_err(to_py)?;
        for a in 0..3 {
            if shape[a] < 2 || lo[a] + shape[a] > dims[a] {
                return Err(ShapeError::new_err(format!(
                    "stored box of {:?} voxels at {:?} does not fit in domain dims {:?} (each axis needs >= 2 voxels)",
                    shape, lo, dims
                )));
            }
        }
        // SAFETY: reading the data pointer of a live array.
        let ptr = unsafe { (*arr.as_array_ptr()).fields.data } as usize;
        Ok(VolumeHandle {
            array: array.clone().unbind(),
            ptr,
            shape,
            strides,
            dtype,
            grid,
            stored_lo: lo,
            cells: OnceLock::new(),
            classes: Mutex::new(None),
            gpu: Mutex::new(None),
        })
    }

    #[getter]
    fn dtype(&self) -> &'static str {
        self.dtype.name()
    }

    #[getter]
    fn array(&self, py: Python<'_>) -> Py<PyAny> {
        self.array.clone_ref(py)
    }

    /// (min, max, nan_count) of the finite voxels; min/max are NaN if none is finite.
    fn value_range(&self, py: Python<'_>) -> (f64, f64, u64) {
        let (r, nans) = py.detach(|| with_view!(self, v => macrocell::value_range(&v)));
        match r {
            Some((lo, hi)) => (lo as f64, hi as f64, nans),
            None => (f64::NAN, f64::NAN, nans),
        }
    }

    /// Histogram of finite values in [lo, hi] with `bins` bins.
    fn histogram<'py>(&self, py: Python<'py>, lo: f32, hi: f32, bins: usize) -> PyResult<Bound<'py, PyArray1<u64>>> {
        if bins == 0 {
            return Err(SceneError::new_err("histogram needs at least one bin"));
        }
        let h = py.detach(|| with_view!(self, v => macrocell::histogram(&v, lo, hi, bins)));
        Ok(h.into_pyarray(py))
    }

    /// Build the macrocell grid now (it is otherwise built at the first render).
    fn prepare(&self, py: Python<'_>) -> (usize, usize, usize) {
        let d = py.detach(|| self.cells().dims);
        (d[0], d[1], d[2])
    }
}

thread_local! {
    /// Render pools by thread count, per calling thread: ranks run as threads of
    /// one process (the in-process communicator) must not queue on one pool.
    static POOLS: std::cell::RefCell<HashMap<usize, Arc<rayon::ThreadPool>>> =
        std::cell::RefCell::new(HashMap::new());
}

fn pool(threads: Option<usize>) -> PyResult<Option<Arc<rayon::ThreadPool>>> {
    let Some(n) = threads else { return Ok(None) };
    if n == 0 {
        return Err(SceneError::new_err("threads must be at least 1"));
    }
    POOLS.with(|pools| {
        let mut map = pools.borrow_mut();
        if let Some(p) = map.get(&n) {
            return Ok(Some(p.clone()));
        }
        let p = Arc::new(
            rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .thread_name(|i| format!("diaphane-{i}"))
                .build()
                .map_err(|e| DiaphaneError::new_err(format!("cannot start {n} render threads: {e}")))?,
        );
        map.insert(n, p.clone());
        Ok(Some(p))
    })
}

/// Run `work` on a helper thread (inside `pool` if given) while this thread,
/// with the GIL released between polls, checks for signals and reports progress.
fn run_interruptible<R: Send>(
    py: Python<'_>,
    control: &Control,
    progress: Option<&Bound<'_, PyAny>>,
    pool: Option<&rayon::ThreadPool>,
    work: impl FnOnce() -> R + Send,
) -> PyResult<R> {
    std::thread::scope(|s| {
        let (tx, mut rx) = mpsc::channel::<()>();
        let handle = s.spawn(move || {
            let r = match pool {
                Some(p) => p.install(work),
                None => work(),
            };
            let _ = tx.send(());
            r
        });
        let mut interrupted: Option<PyErr> = None;
        let mut last_report = 0usize;
        loop {
            // the receiver is Send but not Sync: move it through the detached closure
            let (done, back) = py.detach(move || (rx.recv_timeout(Duration::from_millis(50)).is_ok(), rx));
            rx = back;
            if done {
                break;
            }
            if interrupted.is_none() {
                if let Err(e) = py.check_signals() {
                    control.cancel.store(true, Ordering::Relaxed);
                    interrupted = Some(e);
                }
            }
            if let (Some(cb), None) = (progress, &interrupted) {
                let d = control.tiles_done.load(Ordering::Relaxed);
                if d != last_report {
                    last_report = d;
                    if let Err(e) = cb.call1((d, control.tiles_total.load(Ordering::Relaxed))) {
                        control.cancel.store(true, Ordering::Relaxed);
                        interrupted = Some(e);
                    }
                }
            }
        }
        let r = handle.join().map_err(|_| DiaphaneError::new_err("render thread panicked"))?;
        match interrupted {
            Some(e) => Err(e),
            None => Ok(r),
        }
    })
}

static GPU: OnceLock<Mutex<std::result::Result<diaphane_gpu::Gpu, String>>> = OnceLock::new();

fn gpu() -> &'static Mutex<std::result::Result<diaphane_gpu::Gpu, String>> {
    GPU.get_or_init(|| Mutex::new(diaphane_gpu::Gpu::new().map_err(|e| e.to_string())))
}

fn gpu_err(e: diaphane_gpu::GpuError) -> PyErr {
    match e {
        diaphane_gpu::GpuError::NoAdapter(m) | diaphane_gpu::GpuError::Device(m) => GpuUnavailable::new_err(m),
        other => DiaphaneError::new_err(other.to_string()),
    }
}

/// The GPU adapter (name, backend, device type, capabilities), or raise
/// GpuUnavailable with the reason.
#[pyfunction]
fn gpu_info<'py>(py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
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

fn format_of(name: Option<&str>) -> PyResult<Option<diaphane_gpu::Format>> {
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

fn gpu_render<T: diaphane_gpu::GpuVoxel>(
    volume: &VolumeHandle,
    view: StridedView<'_, T>,
    owned: IndexBox,
    table: &Table,
    params: &RenderParams,
    opts: &diaphane_gpu::GpuOptions,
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
    gv.render(g, &brick, table, params)
}

type CameraArg = ((f64, f64, f64), (f64, f64, f64), (f64, f64, f64), String, f64);

fn camera_of(c: &CameraArg) -> PyResult<Camera> {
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

type TfArg = (Vec<(f64, f32, f32, f32)>, Vec<(f64, f32)>, (f64, f64));

fn table_of(tf: &TfArg, size: usize, step: f64) -> PyResult<Table> {
    let t = TransferFunction {
        colors: tf.0.iter().map(|&(v, r, g, b)| (v, [r, g, b])).collect(),
        opacities: tf.1.clone(),
        domain: tf.2,
    };
    t.bake(size, step).map_err(to_py)
}

fn method_of(name: &str) -> PyResult<Method> {
    Method::from_name(name).ok_or_else(|| {
        let names: Vec<&str> = METHODS.iter().map(|m| m.name).collect();
        SceneError::new_err(format!("unknown render method {name:?}; choose one of {}", names.join(", ")))
    })
}

/// Render the handle's brick (or the whole volume) into a rectangle of the image.
///
/// Returns a dict with `rect`, `kind` ("color" or "scalar"), the pixel arrays
/// (`rgba` H×W×4 premultiplied, or `value` and `count` H×W), `bbox` of the
/// non-empty pixels (or None), `samples`, `rays` and `seconds`.
#[pyfunction]
#[pyo3(signature = (volume, camera, width, height, tf, *, rect=None, owned=None, step=0.5,
    method="composite", shading=None, early_termination=Some(0.99), crop=None, tile=None,
    threads=None, table_size=1024, skipping=true, progress=None, renderer="cpu", gpu_budget=None, gpu_format=None,
    opacity_unit=None))]
#[allow(clippy::too_many_arguments)]
fn render<'py>(
    py: Python<'py>,
    volume: &VolumeHandle,
    camera: CameraArg,
    width: u32,
    height: u32,
    tf: TfArg,
    rect: Option<(u32, u32, u32, u32)>,
    owned: Option<((usize, usize), (usize, usize), (usize, usize))>,
    step: f64,
    method: &str,
    shading: Option<(f32, f32, f32, f32)>,
    early_termination: Option<f32>,
    crop: Option<((f64, f64, f64), (f64, f64, f64))>,
    tile: Option<(u32, u32)>,
    threads: Option<usize>,
    table_size: usize,
    skipping: bool,
    progress: Option<Bound<'py, PyAny>>,
    renderer: &str,
    gpu_budget: Option<u64>,
    gpu_format: Option<&str>,
    opacity_unit: Option<f64>,
) -> PyResult<Bound<'py, PyDict>> {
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
    params.tile = tile.map(|t| [t.0, t.1]);
    params.skipping = skipping;
    let owned_box = match owned {
        Some(((x0, x1), (y0, y1), (z0, z1))) => IndexBox::new([x0, y0, z0], [x1, y1, z1]),
        None => {
            let s = volume.stored_lo;
            IndexBox::new(s, [s[0] + volume.shape[0], s[1] + volume.shape[1], s[2] + volume.shape[2]])
        }
    };
    if renderer == "gpu" {
        let opts = diaphane_gpu::GpuOptions { budget: gpu_budget, format: format_of(gpu_format)? };
        let start = Instant::now();
        let res = py.detach(|| with_view!(volume, v => gpu_render(volume, v, owned_box, &table, &params, &opts)));
        let (image, st) = res.map_err(gpu_err)?;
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
        return Ok(d);
    } else if renderer != "cpu" {
        return Err(SceneError::new_err(format!("renderer must be cpu or gpu, got {renderer:?}")));
    }
    let pool = pool(threads)?;
    let control = Control::default();
    let start = Instant::now();
    let cells_ready = volume.cells.get().is_some();
    let work = || -> Result<_, Error> {
        let (classes, classified) = volume.classification(&table);
        let prep = Prepared { cells: volume.cells(), table: &table, classes: &classes };
        with_view!(volume, v => {
            let brick = Brick::new(v, volume.grid, volume.stored_lo, owned_box)?;
            raycast::render(&brick, &prep, &params, &control).map(|r| (r, classified))
        })
    };
    let result = run_interruptible(py, &control, progress.as_ref(), pool.as_deref(), work)?;
    let seconds = start.elapsed().as_secs_f64();
    let ((image, stats), classified) = result.map_err(to_py)?;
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
    Ok(d)
}

fn partial_dict<'py>(py: Python<'py>, image: dimage::PartialImage) -> PyResult<Bound<'py, PyDict>> {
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
fn finish_projection<'py>(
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

fn contiguous_f32<'a>(a: &'a PyReadonlyArray3<'_, f32>, what: &str) -> PyResult<&'a [f32]> {
    a.as_slice().map_err(|_| ShapeError::new_err(format!("{what} must be C-contiguous")))
}

/// Premultiplied RGBA (H×W×4 float32) over an opaque background to H×W×3 uint8.
#[pyfunction]
fn to_rgb8<'py>(py: Python<'py>, rgba: PyReadonlyArray3<'py, f32>, background: (f32, f32, f32)) -> PyResult<Bound<'py, PyAny>> {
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
fn to_rgba8<'py>(py: Python<'py>, rgba: PyReadonlyArray3<'py, f32>) -> PyResult<Bound<'py, PyAny>> {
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
fn encode_png<'py>(py: Python<'py>, pixels: PyReadonlyArray3<'py, u8>, fast: bool) -> PyResult<Bound<'py, pyo3::types::PyBytes>> {
    let shape = pixels.shape().to_vec();
    let v = pixels.as_array().as_standard_layout().into_owned();
    let s = v.as_slice().unwrap();
    let data = py
        .detach(|| dimage::encode_png(s, shape[1] as u32, shape[0] as u32, shape[2] as u8, fast))
        .map_err(to_py)?;
    Ok(pyo3::types::PyBytes::new(py, &data))
}

fn rect_of(r: (u32, u32, u32, u32)) -> Rect {
    Rect::new(r.0, r.1, r.2, r.3)
}

/// `over` of premultiplied RGBA `src` (covering `src_rect`) into `dst` (covering
/// `dst_rect`), in place, on the overlap; `src_in_front` says which is nearer.
#[pyfunction]
fn blend_color(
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
fn blend_scalar(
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

/// Run-length code of the empty / non-empty pixels of an RGBA image (by alpha)
/// or of a count image: returns (runs uint32, number of non-empty pixels).
#[pyfunction]
fn runs_of<'py>(py: Python<'py>, image: &Bound<'py, PyAny>) -> PyResult<(Bound<'py, PyArray1<u32>>, usize)> {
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

/// The render-method registry: a list of dicts (name, aliases, description, partial, blend).
#[pyfunction]
fn methods<'py>(py: Python<'py>) -> PyResult<Vec<Bound<'py, PyDict>>> {
    METHODS
        .iter()
        .map(|m| {
            let d = PyDict::new(py);
            d.set_item("name", m.name)?;
            d.set_item("aliases", m.aliases.to_vec())?;
            d.set_item("description", m.description)?;
            d.set_item("partial", match m.partial {
                dimage::PartialKind::Color => "color",
                dimage::PartialKind::Scalar => "scalar",
            })?;
            d.set_item("blend", match m.blend {
                Blend::Over => "over",
                Blend::Max => "max",
                Blend::Min => "min",
                Blend::Sum => "sum",
            })?;
            d.set_item("uses_opacity", m.uses_opacity)?;
            Ok(d)
        })
        .collect()
}

/// Screen rectangle (x0, y0, x1, y1) covering a world box in an image, grown by
/// one pixel, or the whole image when the eye is inside or behind its near side.
#[pyfunction]
fn box_rect(camera: CameraArg, width: u32, height: u32, lo: (f64, f64, f64), hi: (f64, f64, f64)) -> PyResult<(u32, u32, u32, u32)> {
    let cam = camera_of(&camera)?;
    let frame = cam.frame(width, height).map_err(to_py)?;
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

/// Bake a transfer function to its table (rows of r, g, b, corrected alpha).
#[pyfunction]
#[pyo3(signature = (tf, step=1.0, table_size=1024))]
fn bake_table<'py>(py: Python<'py>, tf: TfArg, step: f64, table_size: usize) -> PyResult<Bound<'py, PyAny>> {
    let t = table_of(&tf, table_size, step)?;
    let flat: Vec<f32> = t.rgba.iter().flatten().copied().collect();
    Ok(flat.into_pyarray(py).reshape([table_size, 4])?.into_any())
}

/// The instruction set the ray caster runs ("avx512", "avx2" or "baseline"; the
/// environment variable DIAPHANE_ISA=baseline forces the portable path, =avx2
/// the AVX2 one).
#[pyfunction]
fn isa() -> &'static str {
    match raycast::isa() {
        raycast::Isa::Baseline => "baseline",
        #[cfg(target_arch = "x86_64")]
        raycast::Isa::Avx2 => "avx2",
        #[cfg(target_arch = "x86_64")]
        raycast::Isa::Avx512 => "avx512",
    }
}

#[pyfunction]
fn threads_default() -> usize {
    rayon::current_num_threads()
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<VolumeHandle>()?;
    m.add_function(wrap_pyfunction!(render, m)?)?;
    m.add_function(wrap_pyfunction!(finish_projection, m)?)?;
    m.add_function(wrap_pyfunction!(to_rgb8, m)?)?;
    m.add_function(wrap_pyfunction!(to_rgba8, m)?)?;
    m.add_function(wrap_pyfunction!(encode_png, m)?)?;
    m.add_function(wrap_pyfunction!(blend_color, m)?)?;
    m.add_function(wrap_pyfunction!(blend_scalar, m)?)?;
    m.add_function(wrap_pyfunction!(runs_of, m)?)?;
    m.add_function(wrap_pyfunction!(methods, m)?)?;
    m.add_function(wrap_pyfunction!(box_rect, m)?)?;
    m.add_function(wrap_pyfunction!(bake_table, m)?)?;
    m.add_function(wrap_pyfunction!(threads_default, m)?)?;
    m.add("TABLE_SIZE", diaphane_core::transfer::DEFAULT_TABLE_SIZE)?;
    m.add_function(wrap_pyfunction!(isa, m)?)?;
    m.add_function(wrap_pyfunction!(gpu_info, m)?)?;
    Ok(())
}

//! The voxels of a volume or of one brick of it, read in place from a numpy
//! array (any strides, never copied), with the macrocell grid, the last
//! classification and each backend's per-volume state cached on the handle.

use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

use numpy::{IntoPyArray, PyArray1, PyArrayDescrMethods, PyArrayMethods, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use diaphane_core::grid::bricks::{BrickedVolume, VisibleCells};
use diaphane_core::grid::cost;
use diaphane_core::grid::macrocell::{self, Classification, MacrocellGrid};
use diaphane_core::grid::volume::{Grid, StridedView, Voxel};
use diaphane_core::scene::transfer::Table;

use crate::args::{camera_of, method_of, table_of, CameraArg, TfArg};
use crate::{to_py, SceneError, ShapeError};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum DType {
    U8,
    U16,
    I16,
    F32,
}

impl DType {
    pub(crate) fn name(self) -> &'static str {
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
pub(crate) struct VolumeHandle {
    /// Keeps the array (and so the memory `ptr` points into) alive.
    pub(crate) array: Py<PyAny>,
    pub(crate) ptr: usize,
    pub(crate) shape: [usize; 3],
    pub(crate) strides: [isize; 3],
    pub(crate) dtype: DType,
    pub(crate) grid: Grid,
    pub(crate) stored_lo: [usize; 3],
    pub(crate) cells: OnceLock<MacrocellGrid>,
    pub(crate) classes: Mutex<Option<(u64, Arc<Classification>)>>,
    /// The CPU renderer's bricked copy of the voxels (built at the second render).
    pub(crate) bricked: OnceLock<BrickedVolume>,
    /// Which cells of the bricked copy can give a value with opacity, for the
    /// transfer function of the given fingerprint (built at its second render).
    pub(crate) visible: Mutex<Option<(u64, Arc<VisibleCells>)>>,
    /// CPU renders asked of this handle so far.
    pub(crate) cpu_renders: AtomicU32,
    /// GPU bricks, residency and frame buffers, planned for one (budget, format, device) choice.
    pub(crate) gpu: Mutex<Option<(crate::gpu::GpuKey, diaphane_gpu::GpuVolume)>>,
}

macro_rules! with_view {
    ($h:expr, $v:ident => $body:expr) => {{
        // SAFETY: ptr/shape/strides describe the live numpy array held by the handle.
        match $h.dtype {
            $crate::handle::DType::U8 => { let $v = unsafe { $h.view::<u8>() }; $body }
            $crate::handle::DType::U16 => { let $v = unsafe { $h.view::<u16>() }; $body }
            $crate::handle::DType::I16 => { let $v = unsafe { $h.view::<i16>() }; $body }
            $crate::handle::DType::F32 => { let $v = unsafe { $h.view::<f32>() }; $body }
        }
    }};
}
pub(crate) use with_view;

impl VolumeHandle {
    /// # Safety
    /// `T` must be the handle's dtype.
    pub(crate) unsafe fn view<T: Voxel>(&self) -> StridedView<'_, T> {
        StridedView::from_raw(self.ptr as *const T, self.shape, self.strides)
    }

    pub(crate) fn cells(&self) -> &MacrocellGrid {
        self.cells.get_or_init(|| with_view!(self, v => MacrocellGrid::build(&v)))
    }

    /// The bricked copy the CPU renderer samples, and whether it was built now.
    /// A handle rendered once (a single image) never pays for it: it is built
    /// at the second render, when its size is within `budget` bytes.
    pub(crate) fn bricked(&self, budget: u64) -> (Option<&BrickedVolume>, bool) {
        if BrickedVolume::bytes_for(self.shape) > budget {
            return (None, false);
        }
        if let Some(b) = self.bricked.get() {
            return (Some(b), false);
        }
        if self.cpu_renders.fetch_add(1, Ordering::Relaxed) == 0 {
            return (None, false);
        }
        let mut built = false;
        let b = self.bricked.get_or_init(|| {
            built = true;
            with_view!(self, v => BrickedVolume::build(&v))
        });
        (Some(b), built)
    }

    /// The visible-cell mask of the bricked copy `bv` for `table`, and whether
    /// it had to be built; None when the table has more opaque ranges than the
    /// mask tests.  Built only when asked (the caller asks from the second
    /// render with one transfer function on, so dragging through transfer
    /// functions does not pay a pass over the volume per frame).
    pub(crate) fn visible(&self, bv: &BrickedVolume, table: &Table) -> (Option<Arc<VisibleCells>>, bool) {
        let Some(ranges) = table.opaque_ranges() else { return (None, false) };
        let key = table.fingerprint();
        let mut guard = self.visible.lock().unwrap_or_else(|p| p.into_inner());
        if let Some((k, v)) = guard.as_ref() {
            if *k == key && v.ranges == *ranges {
                return (Some(v.clone()), false);
            }
        }
        let v = Arc::new(VisibleCells::build(bv, ranges));
        *guard = Some((key, v.clone()));
        (Some(v), true)
    }

    /// The classification for `table`, and whether it had to be computed.
    pub(crate) fn classification(&self, table: &Table) -> (Arc<Classification>, bool) {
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
            bricked: OnceLock::new(),
            visible: Mutex::new(None),
            cpu_renders: AtomicU32::new(0),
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

    /// The predicted render cost of every macrocell for a view, as a float32
    /// array [mz, my, mx], and the macrocell edge in voxel cells: zero where the
    /// method skips the cell, else the pixels its box covers (`grid/cost.rs`).
    #[pyo3(signature = (camera, width, height, tf, step=0.5, method="composite", table_size=1024))]
    #[allow(clippy::too_many_arguments)]
    fn predicted_cost<'py>(
        &self,
        py: Python<'py>,
        camera: CameraArg,
        width: u32,
        height: u32,
        tf: TfArg,
        step: f64,
        method: &str,
        table_size: usize,
    ) -> PyResult<(Bound<'py, PyAny>, usize)> {
        let frame = camera_of(&camera)?.frame(width, height).map_err(to_py)?;
        let opacity = method_of(method)?.info().uses_opacity;
        let table = table_of(&tf, table_size, step)?;
        let cost = py.detach(|| {
            let (classes, _) = self.classification(&table);
            cost::projected_cost(self.cells(), &classes, &self.grid, self.stored_lo, self.shape, &frame, opacity)
        });
        let d = self.cells().dims;
        let arr = cost.into_pyarray(py).reshape([d[2], d[1], d[0]])?.into_any();
        Ok((arr, 1usize << self.cells().shift))
    }
}

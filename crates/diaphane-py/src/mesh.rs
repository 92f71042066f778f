//! Bindings of the mesh renderer: a handle on a tetrahedral mesh, and one
//! frame of it (GIL released, Ctrl-C checked, as for volumes).

use std::sync::Arc;
use std::time::Instant;

use numpy::{PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use diaphane_core::image::Rect;
use diaphane_core::mesh::{self, MeshParams, TetMesh, Values};
use diaphane_core::backend::Control;
use diaphane_core::scene::transfer::TransferFunction;

use crate::args::{camera_of, method_of, CameraArg, TfArg};
use crate::images::partial_dict;
use crate::run::{pool, run_interruptible};
use crate::{to_py, SceneError, ShapeError};

/// A tetrahedral mesh with its face adjacency, built once and rendered from
/// any camera: MeshHandle(points (n, 3) float64, tets (m, 4) uint32,
/// values float32 per point (n) or per cell (m), per_cell=False).
#[pyclass(frozen, module = "diaphane._native")]
pub(crate) struct MeshHandle {
    mesh: Arc<TetMesh>,
}

#[pymethods]
impl MeshHandle {
    #[new]
    #[pyo3(signature = (points, tets, values, per_cell=false))]
    fn new(
        py: Python<'_>,
        points: PyReadonlyArray2<'_, f64>,
        tets: PyReadonlyArray2<'_, u32>,
        values: PyReadonlyArray1<'_, f32>,
        per_cell: bool,
    ) -> PyResult<Self> {
        if points.shape()[1] != 3 || tets.shape()[1] != 4 {
            return Err(ShapeError::new_err(format!(
                "mesh points must be (n, 3) and tetrahedra (m, 4), got {:?} and {:?}",
                points.shape(),
                tets.shape()
            )));
        }
        let pts: Vec<[f64; 3]> = points.as_array().rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect();
        let cells: Vec<[u32; 4]> = tets.as_array().rows().into_iter().map(|r| [r[0], r[1], r[2], r[3]]).collect();
        let vals = values.as_array().to_vec();
        let vals = if per_cell { Values::Cell(vals) } else { Values::Point(vals) };
        let mesh = py.detach(|| TetMesh::new(pts, cells, vals)).map_err(to_py)?;
        Ok(MeshHandle { mesh: Arc::new(mesh) })
    }

    #[getter]
    fn cells(&self) -> usize {
        self.mesh.len()
    }

    #[getter]
    fn points(&self) -> usize {
        self.mesh.points.len()
    }

    /// One closed boundary surface, convex at every edge.
    #[getter]
    fn convex(&self) -> bool {
        self.mesh.convex
    }

    #[getter]
    fn boundary_faces(&self) -> usize {
        self.mesh.boundary.len()
    }

    /// Faces shared by three or more cells (overlapping cells).
    #[getter]
    fn overshared_faces(&self) -> usize {
        self.mesh.overshared_faces
    }

    /// (min, max) of the finite values, or None.
    fn value_range(&self, py: Python<'_>) -> Option<(f32, f32)> {
        py.detach(|| self.mesh.value_range())
    }
}

fn profile_dict<'py>(py: Python<'py>, p: &mesh::ThreadProfile) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("tasks", p.tasks)?;
    d.set_item("segments", p.segments)?;
    for (k, v) in [
        ("startup", p.startup_ns),
        ("render", p.render_ns),
        ("sync", p.sync_ns),
        ("wait", p.wait_ns),
        ("imbalance", p.imbalance_ns),
    ] {
        d.set_item(k, v as f64 * 1e-9)?;
    }
    d.set_item("histogram", p.hist.to_vec())?;
    Ok(d)
}

/// Render a mesh into a rectangle of the image by cell projection.
///
/// Returns a dict like `render`: `rect`, `kind`, the pixel arrays, `bbox`,
/// and the frame's statistics (`segments`, `kept`, graph sizes, `cycles`,
/// `threads`: one execution profile per thread, in seconds).
#[pyfunction]
#[pyo3(signature = (mesh, camera, width, height, tf, *, rect=None, method="composite", unit_distance=1.0,
    early_termination=None, threads=None, progress=None, clip_planes=None))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn render_mesh<'py>(
    py: Python<'py>,
    mesh: &MeshHandle,
    camera: CameraArg,
    width: u32,
    height: u32,
    tf: TfArg,
    rect: Option<(u32, u32, u32, u32)>,
    method: &str,
    unit_distance: f64,
    early_termination: Option<f32>,
    threads: Option<usize>,
    progress: Option<Bound<'py, PyAny>>,
    clip_planes: Option<Vec<([f64; 3], [f64; 3])>>,
) -> PyResult<Bound<'py, PyDict>> {
    let cam = camera_of(&camera)?;
    let method = method_of(method)?;
    let tf = TransferFunction {
        colors: tf.0.iter().map(|&(v, r, g, b)| (v, [r, g, b])).collect(),
        opacities: tf.1.clone(),
        domain: tf.2,
    };
    tf.validate().map_err(to_py)?;
    if let Some(t) = early_termination {
        if !(t > 0.0 && t <= 1.0) {
            return Err(SceneError::new_err(format!("early_termination must be in (0, 1], got {t}")));
        }
    }
    let params = MeshParams {
        camera: cam,
        width,
        height,
        rect: rect.map(|r| Rect::new(r.0, r.1, r.2, r.3)).unwrap_or(Rect::new(0, 0, width, height)),
        method,
        unit_distance,
        early_termination,
        clip_planes: clip_planes.unwrap_or_default(),
    };
    let pool = pool(threads)?;
    let control = Control::default();
    let start = Instant::now();
    let m = Arc::clone(&mesh.mesh);
    let work = || mesh::render(&m, &tf, &params, &control);
    let result = run_interruptible(py, &control, progress.as_ref(), pool.as_deref(), work)?;
    let seconds = start.elapsed().as_secs_f64();
    let (image, st) = result.map_err(to_py)?;
    let d = partial_dict(py, image)?;
    d.set_item("seconds", seconds)?;
    d.set_item("loop_seconds", st.wall_ns as f64 * 1e-9)?;
    d.set_item("setup_seconds", st.setup_ns as f64 * 1e-9)?;
    d.set_item("segments", st.segments)?;
    d.set_item("cells", st.cells)?;
    d.set_item("kept", st.kept)?;
    d.set_item("face_edges", st.face_edges)?;
    d.set_item("gap_edges", st.gap_edges)?;
    d.set_item("boundary_fragments", st.boundary_fragments)?;
    d.set_item("hidden", st.hidden)?;
    d.set_item("cycles", st.cycles)?;
    d.set_item("cycle_cells", st.cycle_cells)?;
    d.set_item("largest_cycle", st.largest_cycle)?;
    let threads: PyResult<Vec<_>> = st.threads.iter().map(|p| profile_dict(py, p)).collect();
    d.set_item("threads", threads?)?;
    Ok(d)
}

//! Registries and facts of the core, for Python: the render methods, the
//! baked table, the instruction set in use, the default thread count.

use numpy::{IntoPyArray, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use diaphane_core::cpu;
use diaphane_core::scene::methods::{Blend, PartialKind, METHODS};

use crate::args::{table_of, TfArg};

/// The render-method registry: a list of dicts (name, aliases, description, partial, blend).
#[pyfunction]
pub(crate) fn methods<'py>(py: Python<'py>) -> PyResult<Vec<Bound<'py, PyDict>>> {
    METHODS
        .iter()
        .map(|m| {
            let d = PyDict::new(py);
            d.set_item("name", m.name)?;
            d.set_item("aliases", m.aliases.to_vec())?;
            d.set_item("description", m.description)?;
            d.set_item("partial", match m.partial {
                PartialKind::Color => "color",
                PartialKind::Scalar => "scalar",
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

/// Bake a transfer function to its table (rows of r, g, b, corrected alpha).
#[pyfunction]
#[pyo3(signature = (tf, step=1.0, table_size=1024))]
pub(crate) fn bake_table<'py>(py: Python<'py>, tf: TfArg, step: f64, table_size: usize) -> PyResult<Bound<'py, PyAny>> {
    let t = table_of(&tf, table_size, step)?;
    let flat: Vec<f32> = t.rgba.iter().flatten().copied().collect();
    Ok(flat.into_pyarray(py).reshape([table_size, 4])?.into_any())
}

/// The instruction set the ray caster runs ("avx512", "avx2" or "baseline"; the
/// environment variable DIAPHANE_ISA=baseline forces the portable path, =avx2
/// the AVX2 one).
#[pyfunction]
pub(crate) fn isa() -> &'static str {
    match cpu::isa() {
        cpu::Isa::Baseline => "baseline",
        #[cfg(target_arch = "x86_64")]
        cpu::Isa::Avx2 => "avx2",
        #[cfg(target_arch = "x86_64")]
        cpu::Isa::Avx512 => "avx512",
    }
}

#[pyfunction]
pub(crate) fn threads_default() -> usize {
    rayon::current_num_threads()
}

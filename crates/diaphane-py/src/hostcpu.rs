//! What this CPU offers the ray caster, as its run-time dispatch sees it
//! (`diaphane doctor` prints it beside `isa()`, the path actually taken).

use pyo3::prelude::*;
use pyo3::types::PyDict;

/// The instruction-set extensions the wider tile loops are compiled with
/// (`cpu/tiles.rs`: AVX2 needs avx, avx2, bmi1, bmi2, lzcnt, popcnt; AVX-512
/// adds avx512f, avx512vl, avx512dq), each mapped to whether this CPU has it.
/// Empty on other architectures, where the portable loop runs.
#[pyfunction]
pub fn cpu_features(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    let d = PyDict::new(py);
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        let found = [
            ("avx", has!("avx")),
            ("avx2", has!("avx2")),
            ("bmi1", has!("bmi1")),
            ("bmi2", has!("bmi2")),
            ("lzcnt", has!("lzcnt")),
            ("popcnt", has!("popcnt")),
            ("avx512f", has!("avx512f")),
            ("avx512vl", has!("avx512vl")),
            ("avx512dq", has!("avx512dq")),
        ];
        for (name, present) in found {
            d.set_item(name, present)?;
        }
    }
    Ok(d)
}

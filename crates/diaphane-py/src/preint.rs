//! The pre-integrated table of a render, built once per (transfer function,
//! step) and kept for the next frames (an orbit rebuilds nothing).

use std::collections::hash_map::DefaultHasher;
use std::hash::{Hash, Hasher};
use std::sync::{Arc, Mutex};

use pyo3::prelude::*;

use diaphane_core::scene::preint::{PreTable, PREINT_SIZE};
use diaphane_core::scene::transfer::TransferFunction;

use crate::args::TfArg;
use crate::to_py;

static LAST: Mutex<Option<(u64, Arc<PreTable>)>> = Mutex::new(None);

/// The table for `tf` at lattice step `step` (reference lengths), from the cache when it matches.
pub(crate) fn preint_table(py: Python<'_>, tf: &TfArg, step: f64) -> PyResult<Arc<PreTable>> {
    let mut h = DefaultHasher::new();
    for &(v, r, g, b) in &tf.0 {
        (v.to_bits(), r.to_bits(), g.to_bits(), b.to_bits()).hash(&mut h);
    }
    for &(v, a) in &tf.1 {
        (v.to_bits(), a.to_bits()).hash(&mut h);
    }
    (tf.2 .0.to_bits(), tf.2 .1.to_bits(), step.to_bits()).hash(&mut h);
    let key = h.finish();
    if let Some((k, t)) = LAST.lock().unwrap_or_else(|p| p.into_inner()).as_ref() {
        if *k == key {
            return Ok(t.clone());
        }
    }
    let t = TransferFunction {
        colors: tf.0.iter().map(|&(v, r, g, b)| (v, [r, g, b])).collect(),
        opacities: tf.1.clone(),
        domain: tf.2,
    };
    let table = Arc::new(py.detach(|| PreTable::build(&t, PREINT_SIZE, step)).map_err(to_py)?);
    *LAST.lock().unwrap_or_else(|p| p.into_inner()) = Some((key, table.clone()));
    Ok(table)
}

//! The pre-integrated table of a render, built once per (transfer function,
//! step) and kept for the next frames (an orbit rebuilds nothing; the last
//! few tables are kept, so alternating two steps rebuilds nothing either).

use std::collections::hash_map::DefaultHasher;
use std::hash::{Hash, Hasher};
use std::sync::{Arc, Mutex};

use pyo3::prelude::*;

use diaphane_core::scene::preint::{PreTable, PREINT_SIZE};
use diaphane_core::scene::transfer::TransferFunction;

use crate::args::TfArg;
use crate::to_py;

/// Tables kept (1 MiB each), most recently used last.
const KEEP: usize = 4;

static LAST: Mutex<Vec<(u64, Arc<PreTable>)>> = Mutex::new(Vec::new());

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
    {
        let mut kept = LAST.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(i) = kept.iter().position(|(k, _)| *k == key) {
            let hit = kept.remove(i);
            let t = hit.1.clone();
            kept.push(hit);
            return Ok(t);
        }
    }
    let t = TransferFunction {
        colors: tf.0.iter().map(|&(v, r, g, b)| (v, [r, g, b])).collect(),
        opacities: tf.1.clone(),
        domain: tf.2,
    };
    let table = Arc::new(py.detach(|| PreTable::build(&t, PREINT_SIZE, step)).map_err(to_py)?);
    let mut kept = LAST.lock().unwrap_or_else(|p| p.into_inner());
    if kept.len() >= KEEP {
        kept.remove(0);
    }
    kept.push((key, table.clone()));
    Ok(table)
}

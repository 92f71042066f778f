//! Running a render off the Python thread: per-thread render pools, and a
//! helper thread polled for Ctrl-C and progress while the GIL is released.

use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::sync::{mpsc, Arc};
use std::time::Duration;

use pyo3::prelude::*;

use diaphane_core::backend::Control;

use crate::{DiaphaneError, SceneError};

thread_local! {
    /// Render pools by thread count, per calling thread: ranks run as threads of
    /// one process (the in-process communicator) must not queue on one pool.
    static POOLS: std::cell::RefCell<HashMap<usize, Arc<rayon::ThreadPool>>> =
        std::cell::RefCell::new(HashMap::new());
}

pub(crate) fn pool(threads: Option<usize>) -> PyResult<Option<Arc<rayon::ThreadPool>>> {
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
pub(crate) fn run_interruptible<R: Send>(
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

//! Shared-memory execution of a visibility graph: a ready list, atomic
//! predecessor counts, and an execution profile per thread.
//!
//! Every thread of the pool runs one worker.  A worker takes a ready node from
//! its own stack (the successors it just released: neighbouring cells, warm in
//! cache), else a batch from the shared list of sources, else steals the
//! oldest node of another worker; draws it; then decrements the count of each
//! successor and pushes those that reach zero.  Pixels are written with
//! relaxed atomic stores: the graph guarantees that two nodes drawn at the
//! same time never share a pixel, and a count reaching zero (acquire/release)
//! makes a node's pixels visible to every node after it.
//!
//! The profile splits each worker's share of the frame (threads × wall) into
//! the classic categories: start-up (the frame's set-up until the worker's
//! first node: graph construction runs on all threads), rendering (drawing
//! nodes), synchronisation (taking nodes and releasing successors), waiting
//! for ready cells (idle while nodes remain that are not ready) and
//! end-of-frame imbalance (idle once every node has been taken).

use std::sync::atomic::{AtomicBool, AtomicU32, AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use crossbeam_deque::{Injector, Steal, Stealer, Worker};

use crate::backend::Control;

/// Task lengths are binned by powers of two nanoseconds.
pub const HISTOGRAM_BINS: usize = 32;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ThreadProfile {
    pub tasks: u64,
    pub segments: u64,
    pub startup_ns: u64,
    pub render_ns: u64,
    pub sync_ns: u64,
    pub wait_ns: u64,
    pub imbalance_ns: u64,
    /// `hist[k]`: tasks that took `[2^k, 2^(k+1))` ns to draw.
    pub hist: [u64; HISTOGRAM_BINS],
}

impl Default for ThreadProfile {
    fn default() -> Self {
        ThreadProfile {
            tasks: 0,
            segments: 0,
            startup_ns: 0,
            render_ns: 0,
            sync_ns: 0,
            wait_ns: 0,
            imbalance_ns: 0,
            hist: [0; HISTOGRAM_BINS],
        }
    }
}

impl ThreadProfile {
    fn add(&mut self, o: &ThreadProfile) {
        self.tasks += o.tasks;
        self.segments += o.segments;
        self.startup_ns += o.startup_ns;
        self.render_ns += o.render_ns;
        self.sync_ns += o.sync_ns;
        self.wait_ns += o.wait_ns;
        self.imbalance_ns += o.imbalance_ns;
        for k in 0..HISTOGRAM_BINS {
            self.hist[k] += o.hist[k];
        }
    }

    /// Account the frame's remaining time (between rounds, after the last
    /// one) as waiting, so the categories add up to `wall_ns`.
    pub fn close(&mut self, wall_ns: u64) {
        let used = self.startup_ns + self.render_ns + self.sync_ns + self.wait_ns + self.imbalance_ns;
        self.wait_ns += wall_ns.saturating_sub(used);
    }
}

/// How a round ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Outcome {
    Finished,
    /// Nodes remain but none is ready: they wait on a cycle.
    Stalled,
    Cancelled,
}

pub(crate) struct Round<'a> {
    pub sources: &'a [u32],
    pub indegree: &'a [AtomicU32],
    /// Nodes this round will draw if nothing stalls.
    pub total: usize,
    /// When the frame started (for the start-up category).
    pub start: Instant,
    /// Whether this round begins the frame (its workers' first nodes end start-up).
    pub first_round: bool,
    pub control: &'a Control,
}

fn ns(start: Instant) -> u64 {
    start.elapsed().as_nanos() as u64
}

/// Run one round over the current rayon pool.  `draw(node)` returns the
/// segments it drew; `successors(node, f)` calls `f` on each successor.
/// Per-thread profiles are added to `profiles`.
pub(crate) fn run<D, S>(round: &Round, profiles: &mut Vec<ThreadProfile>, draw: D, successors: S) -> Outcome
where
    D: Fn(u32) -> u64 + Sync,
    S: Fn(u32, &mut dyn FnMut(u32)) + Sync,
{
    let threads = rayon::current_num_threads().max(1);
    let injector = Injector::new();
    for &s in round.sources {
        injector.push(s);
    }
    let workers: Vec<Worker<u32>> = (0..threads).map(|_| Worker::new_lifo()).collect();
    let stealers: Vec<Stealer<u32>> = workers.iter().map(|w| w.stealer()).collect();
    let slots: Vec<Mutex<Option<Worker<u32>>>> = workers.into_iter().map(|w| Mutex::new(Some(w))).collect();
    let in_flight = AtomicUsize::new(0);
    let taken = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let stalled = AtomicBool::new(false);
    let body = |me: usize| -> ThreadProfile {
        let local = slots[me % threads].lock().unwrap_or_else(|p| p.into_inner()).take();
        let mut prof = ThreadProfile::default();
        let Some(local) = local else { return prof };
        let mut first = round.first_round;
        // the first round's start-up runs from the frame's start (graph construction)
        let mut mark = if round.first_round { 0 } else { ns(round.start) };
        let mut spins = 0u32;
        loop {
            if round.control.cancel.load(Ordering::Relaxed) {
                break;
            }
            in_flight.fetch_add(1, Ordering::SeqCst);
            match find(&local, &injector, &stealers, me) {
                Some(node) => {
                    taken.fetch_add(1, Ordering::Relaxed);
                    let got = ns(round.start);
                    if first {
                        prof.startup_ns += got.saturating_sub(mark);
                        first = false;
                    } else {
                        prof.sync_ns += got.saturating_sub(mark);
                    }
                    prof.segments += draw(node);
                    let drawn = ns(round.start);
                    let len = drawn.saturating_sub(got);
                    prof.render_ns += len;
                    prof.tasks += 1;
                    prof.hist[(64 - len.max(1).leading_zeros() as usize - 1).min(HISTOGRAM_BINS - 1)] += 1;
                    successors(node, &mut |s| {
                        if round.indegree[s as usize].fetch_sub(1, Ordering::AcqRel) == 1 {
                            local.push(s);
                        }
                    });
                    let d = done.fetch_add(1, Ordering::SeqCst) + 1;
                    if d.is_multiple_of(1024) {
                        round.control.tiles_done.fetch_add(1024, Ordering::Relaxed);
                    }
                    in_flight.fetch_sub(1, Ordering::SeqCst);
                    mark = ns(round.start);
                    prof.sync_ns += mark.saturating_sub(drawn);
                    spins = 0;
                }
                None => {
                    in_flight.fetch_sub(1, Ordering::SeqCst);
                    let now = ns(round.start);
                    let idle = now.saturating_sub(mark);
                    if first {
                        prof.startup_ns += idle;
                    } else if taken.load(Ordering::Relaxed) >= round.total {
                        prof.imbalance_ns += idle;
                    } else {
                        prof.wait_ns += idle;
                    }
                    mark = now;
                    if done.load(Ordering::SeqCst) >= round.total || stalled.load(Ordering::Relaxed) {
                        break;
                    }
                    if in_flight.load(Ordering::SeqCst) == 0
                        && injector.is_empty()
                        && stealers.iter().all(|s| s.is_empty())
                        && done.load(Ordering::SeqCst) < round.total
                    {
                        stalled.store(true, Ordering::Relaxed);
                        break;
                    }
                    spins += 1;
                    if spins < 64 {
                        std::hint::spin_loop();
                    } else {
                        std::thread::yield_now();
                    }
                }
            }
        }
        let end = ns(round.start);
        let idle = end.saturating_sub(mark);
        if taken.load(Ordering::Relaxed) >= round.total {
            prof.imbalance_ns += idle;
        } else {
            prof.wait_ns += idle;
        }
        prof
    };
    let results: Vec<ThreadProfile> = if threads == 1 {
        vec![body(0)]
    } else {
        rayon::broadcast(|ctx| body(ctx.index()))
    };
    if profiles.len() < results.len() {
        profiles.resize(results.len(), ThreadProfile::default());
    }
    for (p, r) in profiles.iter_mut().zip(&results) {
        p.add(r);
    }
    let d = done.load(Ordering::SeqCst);
    round.control.tiles_done.fetch_add(d % 1024, Ordering::Relaxed);
    if round.control.cancel.load(Ordering::Relaxed) {
        Outcome::Cancelled
    } else if d >= round.total {
        Outcome::Finished
    } else {
        Outcome::Stalled
    }
}

fn find(local: &Worker<u32>, injector: &Injector<u32>, stealers: &[Stealer<u32>], me: usize) -> Option<u32> {
    if let Some(t) = local.pop() {
        return Some(t);
    }
    loop {
        let mut retry = false;
        match injector.steal_batch_and_pop(local) {
            Steal::Success(t) => return Some(t),
            Steal::Retry => retry = true,
            Steal::Empty => {}
        }
        let n = stealers.len();
        for k in 1..n {
            match stealers[(me + k) % n].steal() {
                Steal::Success(t) => return Some(t),
                Steal::Retry => retry = true,
                Steal::Empty => {}
            }
        }
        if !retry {
            return None;
        }
    }
}

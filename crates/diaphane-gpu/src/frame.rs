//! The buffers of a frame, kept from frame to frame: the per-pixel accumulator,
//! the counters (bounding rectangle of the non-empty pixels, samples per row of
//! workgroups), their read-back buffers, the per-pass uniform slots, the baked
//! table and the timestamp queries.  A buffer is replaced only when a frame
//! needs more than it holds (or far less: it shrinks below a quarter), so a
//! sequence of frames of one size allocates nothing; every replacement bumps
//! `generation`, which tells the bricks' cached bind groups they are stale.

use diaphane_core::scene::preint::PreTable;
use diaphane_core::scene::transfer::Table;

use crate::device::{map_read, Gpu};
use crate::params::SLOT_BYTES;
use crate::residency::Residency;
use crate::Result;

/// What a ray-casting frame needs from the buffers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameSize {
    /// pixels of the image rectangle
    pub pixels: usize,
    /// rows of workgroups (one sample counter each)
    pub rows: usize,
    /// passes (one uniform slot and two timestamps each)
    pub passes: usize,
    /// table entries
    pub entries: usize,
}

/// Words of the counters buffer before the per-row sample counts: the bounding
/// rectangle as max(!x0), max(!y0), max(x1), max(y1) (all zero: no pixel).
pub const BOUNDS_WORDS: usize = 4;

pub(crate) struct Sized {
    pub buffer: wgpu::Buffer,
    /// what it holds, in units of the frame size it serves
    pub capacity: usize,
    pub bytes: u64,
}

/// The reused buffers.
#[derive(Default)]
pub struct FrameBuffers {
    acc: Option<Sized>,
    readback: Option<Sized>,
    counters: Option<Sized>,
    counters_read: Option<Sized>,
    uniform: Option<Sized>,
    table: Option<Sized>,
    queries: Option<(wgpu::QuerySet, Sized, Sized)>,
    /// the table last uploaded (colour and opacity), to upload only changes
    table_entries: Vec<[f32; 4]>,
    /// bumped whenever a buffer a bind group refers to is replaced
    pub generation: u64,
    /// host copies of mapped buffers (reused)
    pub host: Vec<u8>,
    pub host_counters: Vec<u8>,
    /// buffers created over the life of these frames (a test reads it)
    pub allocations: u64,
}

fn need(current: &Option<Sized>, n: usize) -> bool {
    match current {
        None => true,
        Some(s) => n > s.capacity || n * 4 < s.capacity,
    }
}

/// Replace `slot` by a buffer of `n` units of `unit` bytes (+ `extra`) unless it
/// holds them already; the bytes are counted against the residency's budget.
#[allow(clippy::too_many_arguments)]
pub(crate) fn fit(
    gpu: &Gpu,
    res: &mut Residency,
    slot: &mut Option<Sized>,
    label: &str,
    n: usize,
    unit: u64,
    extra: u64,
    usage: wgpu::BufferUsages,
) -> Result<bool> {
    if !need(slot, n) {
        return Ok(false);
    }
    let bytes = (n.max(1) as u64 * unit + extra).next_multiple_of(16);
    if let Some(s) = slot.take() {
        s.buffer.destroy();
        res.release(s.bytes);
    }
    res.evict_for(gpu, bytes, None)?;
    res.account(bytes)?;
    let buffer = gpu.device.create_buffer(&wgpu::BufferDescriptor { label: Some(label), size: bytes, usage, mapped_at_creation: false });
    *slot = Some(Sized { buffer, capacity: n.max(1), bytes });
    Ok(true)
}

impl FrameBuffers {
    /// What every technique needs: `passes` uniform slots, a table of
    /// `entries`, and timestamps for the passes.
    pub fn prepare_common(&mut self, gpu: &Gpu, res: &mut Residency, passes: usize, entries: usize) -> Result<()> {
        use wgpu::BufferUsages as U;
        if fit(gpu, res, &mut self.uniform, "params", passes, SLOT_BYTES, 0, U::UNIFORM | U::COPY_DST)? {
            self.replaced(true);
        }
        if fit(gpu, res, &mut self.table, "table", entries, 16, 0, U::STORAGE | U::COPY_DST)? {
            self.replaced(true);
            self.table_entries.clear();
        }
        if gpu.summary.timestamps && self.queries.as_ref().is_none_or(|q| q.1.capacity < passes) {
            if let Some((qs, a, b)) = self.queries.take() {
                qs.destroy();
                a.buffer.destroy();
                b.buffer.destroy();
            }
            let n = passes.max(1);
            let bytes = (n * 16) as u64;
            let qs = gpu.device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("timestamps"),
                ty: wgpu::QueryType::Timestamp,
                count: (2 * n) as u32,
            });
            let mk = |label: &'static str, usage| wgpu::BufferDescriptor { label: Some(label), size: bytes, usage, mapped_at_creation: false };
            let resolve = gpu.device.create_buffer(&mk("timestamps", U::QUERY_RESOLVE | U::COPY_SRC));
            let read = gpu.device.create_buffer(&mk("timestamps read", U::MAP_READ | U::COPY_DST));
            self.allocations += 3;
            self.queries = Some((qs, Sized { buffer: resolve, capacity: n, bytes }, Sized { buffer: read, capacity: n, bytes }));
        }
        Ok(())
    }

    /// The ray caster's buffers for `size` (and the common ones).
    pub fn prepare(&mut self, gpu: &Gpu, res: &mut Residency, size: FrameSize) -> Result<()> {
        use wgpu::BufferUsages as U;
        self.prepare_common(gpu, res, size.passes, size.entries)?;
        let bounds = BOUNDS_WORDS as u64 * 4;
        let px = size.pixels;
        if fit(gpu, res, &mut self.acc, "accumulator", px, 16, 0, U::STORAGE | U::COPY_SRC | U::COPY_DST)? {
            self.replaced(true);
        }
        if fit(gpu, res, &mut self.readback, "readback", px, 16, 0, U::MAP_READ | U::COPY_DST)? {
            self.replaced(false);
        }
        if fit(gpu, res, &mut self.counters, "counters", size.rows, 4, bounds, U::STORAGE | U::COPY_SRC | U::COPY_DST)? {
            self.replaced(true);
        }
        if fit(gpu, res, &mut self.counters_read, "counters read", size.rows, 4, bounds, U::MAP_READ | U::COPY_DST)? {
            self.replaced(false);
        }
        Ok(())
    }

    fn replaced(&mut self, bound: bool) {
        self.allocations += 1;
        if bound {
            self.generation += 1;
        }
    }

    /// Upload the table if it differs from the one on the device; with a
    /// pre-integrated table, the 1D table is followed by its entries and by
    /// the 1D table's prefix counts of non-zero opacity (in `.x`), which the
    /// shader's transparency test reads ([`table_entries`]).
    pub fn upload_table(&mut self, gpu: &Gpu, table: &Table, preint: Option<&PreTable>) {
        let entries = table_entries(table, preint);
        if self.table_entries == entries {
            return;
        }
        let bytes: Vec<u8> = entries.iter().flat_map(|e| e.iter().flat_map(|v| v.to_le_bytes())).collect();
        gpu.queue.write_buffer(self.table(), 0, &bytes);
        self.table_entries = entries;
    }

    pub fn acc(&self) -> &wgpu::Buffer {
        &self.acc.as_ref().expect("prepared").buffer
    }
    pub fn readback(&self) -> &wgpu::Buffer {
        &self.readback.as_ref().expect("prepared").buffer
    }
    pub fn counters(&self) -> &wgpu::Buffer {
        &self.counters.as_ref().expect("prepared").buffer
    }
    pub fn counters_read(&self) -> &wgpu::Buffer {
        &self.counters_read.as_ref().expect("prepared").buffer
    }
    pub fn uniform(&self) -> &wgpu::Buffer {
        &self.uniform.as_ref().expect("prepared").buffer
    }
    pub fn table(&self) -> &wgpu::Buffer {
        &self.table.as_ref().expect("prepared").buffer
    }

    /// The timestamp query set, if the adapter has timestamps.
    pub fn query_set(&self) -> Option<&wgpu::QuerySet> {
        self.queries.as_ref().map(|q| &q.0)
    }

    /// Resolve the timestamps of `passes` passes into their read buffer.
    pub fn resolve_timestamps(&self, enc: &mut wgpu::CommandEncoder, passes: usize) {
        if let Some((qs, resolve, read)) = &self.queries {
            if passes > 0 {
                enc.resolve_query_set(qs, 0..(2 * passes) as u32, &resolve.buffer, 0);
                enc.copy_buffer_to_buffer(&resolve.buffer, 0, &read.buffer, 0, (passes * 16) as u64);
            }
        }
    }

    /// GPU nanoseconds of `passes` passes (after `resolve_timestamps` ran).
    pub fn pass_nanoseconds(&self, gpu: &Gpu, passes: usize) -> Result<Option<f64>> {
        let Some((_, _, read)) = &self.queries else { return Ok(None) };
        if passes == 0 {
            return Ok(Some(0.0));
        }
        let mut ts = Vec::new();
        map_read(gpu, &read.buffer, (passes * 16) as u64, &mut ts)?;
        let mut ns = 0.0;
        for p in ts.chunks_exact(16) {
            let a = u64::from_le_bytes(p[0..8].try_into().expect("8 bytes"));
            let z = u64::from_le_bytes(p[8..16].try_into().expect("8 bytes"));
            ns += z.saturating_sub(a) as f64 * gpu.timestamp_period as f64;
        }
        Ok(Some(ns))
    }

}

/// The entries of the table buffer: the 1D table, then (pre-integrating) the
/// pre-integrated table row by row and the 1D table's non-zero prefix counts.
pub(crate) fn table_entries(table: &Table, preint: Option<&PreTable>) -> Vec<[f32; 4]> {
    let mut out = table.rgba.clone();
    if let Some(p) = preint {
        out.extend_from_slice(p.entries());
        out.extend(table.nonzero_counts().iter().map(|&c| [c as f32, 0.0, 0.0, 0.0]));
    }
    out
}

//! The CPU ray caster.
//!
//! ## About this technique
//!
//! Every ray samples the volume on one global lattice: `t_k = k * dt` from the
//! ray's start, `p = start + (k * dt) * dir`, `dt = step * min(spacing)`.  A
//! renderer takes the samples whose *position* lies in the region it owns
//! (DESIGN §2).  A slab test against that region gives a range of `k`, widened by
//! one step on each side, and its two ends are then trimmed by testing the
//! sample points themselves; because each coordinate of `p` is a monotone
//! function of `k`, the samples inside form one contiguous range.  Bricks of a
//! split volume therefore take disjoint sets of samples whose union is exactly
//! the set the whole volume takes, and composite to the same image.
//!
//! Values come from trilinear interpolation in the stored box (cell index clamped
//! to its last cell, fractions to [0, 1]).  Empty space is skipped through the
//! macrocell grid: when a sample falls in a macrocell the method may skip, the
//! walk jumps to the first lattice sample at or beyond the macrocell's exit, so
//! skipping never moves a sample; the jump stops a hair short of the exit and the
//! sample it lands on is classified by its own position again.
//!
//! Rays are grouped into tiles (16×16 by default) scheduled over rayon by work
//! stealing; each tile checks a cancel flag so a long render can be stopped.

mod methods;
mod shading;
#[cfg(target_arch = "x86_64")]
mod simd;

pub use methods::{Blend, Method, MethodInfo, METHODS};
pub use shading::Shading;

use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};

use rayon::prelude::*;

use crate::camera::{Camera, RayFrame};
use crate::error::{invalid, Error, Result};
use crate::geom::Vec3;
use crate::image::{PartialData, PartialImage, Rect};
use crate::macrocell::{Classification, MacrocellGrid};
use crate::transfer::Table;
use crate::volume::{Brick, Region, StridedView, Voxel};
use methods::{Accumulate, Average, Cell, Composite, Maximum, Minimum};

/// Samples whose values are computed together before the method sees them.
const BATCH: usize = 8;

/// Everything about a frame except the data.
#[derive(Debug, Clone)]
pub struct RenderParams {
    pub camera: Camera,
    pub width: u32,
    pub height: u32,
    /// Part of the image to render (global pixel coordinates).
    pub rect: Rect,
    /// Lattice step in units of the smallest voxel spacing.
    pub step: f64,
    pub method: Method,
    pub shading: Option<Shading>,
    /// Stop a ray once its opacity reaches this; `None` renders exactly.
    pub early_termination: Option<f32>,
    /// Closed world-space crop box `(lo, hi)`.
    pub crop: Option<([f64; 3], [f64; 3])>,
    /// Task shape in pixels (width, height); `None` picks one per view: strips
    /// two pixels thick along the screen direction nearest in memory.  `[width, 1]` gives scanlines and `[1, 1]` single pixels,
    /// for measuring their cost.
    pub tile: Option<[u32; 2]>,
    /// Empty-space skipping through the macrocell grid (off only to measure it
    /// or to show that it changes nothing).
    pub skipping: bool,
}

impl RenderParams {
    pub fn new(camera: Camera, width: u32, height: u32) -> Self {
        RenderParams {
            camera,
            width,
            height,
            rect: Rect::new(0, 0, width, height),
            step: 0.5,
            method: Method::Composite,
            shading: None,
            early_termination: Some(0.99),
            crop: None,
            tile: None,
            skipping: true,
        }
    }
}

/// Cancellation and progress shared with the caller.
#[derive(Debug, Default)]
pub struct Control {
    pub cancel: AtomicBool,
    pub tiles_done: AtomicUsize,
    pub tiles_total: AtomicUsize,
}

#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RenderStats {
    /// Samples interpolated (including transparent ones, excluding skipped space).
    pub samples: u64,
    /// Rays that intersected the owned region.
    pub rays: u64,
    pub tiles: u64,
    /// Wall time of the tile loop, nanoseconds.
    pub wall_ns: u64,
    /// Execution profile, one entry per render worker.
    pub workers: Vec<WorkerProfile>,
}

/// What one render worker did during a frame (times in nanoseconds from the
/// start of the tile loop).  Between its first and last task a worker is either
/// rendering (`busy_ns`) or fetching its next task; before the first and after
/// the last it waits.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WorkerProfile {
    pub tasks: u64,
    pub busy_ns: u64,
    pub first_ns: u64,
    pub last_ns: u64,
}

/// Per-brick state that does not depend on the camera: the macrocell grid and
/// the transfer function classification it was last given.
pub struct Prepared<'a> {
    pub cells: &'a MacrocellGrid,
    pub table: &'a Table,
    /// `cells` classified against `table` (see [`MacrocellGrid::classify`]).
    pub classes: &'a Classification,
}

struct Ctx<'a, T> {
    data: StridedView<'a, T>,
    /// The owned region (∩ crop) in continuous voxel coordinates of the domain.
    region: Region,
    frame: RayFrame,
    dt: f64,
    inv_dt: f64,
    origin: [f64; 3],
    inv_spacing: [f64; 3],
    dims: [i64; 3],
    stored_lo: [i64; 3],
    /// Global index of the last stored cell per axis.
    cell_hi: [i64; 3],
    /// Last stored plane per axis (global).
    plane_hi: [i64; 3],
    shift: u32,
    mdims: [usize; 3],
    cells: &'a MacrocellGrid,
    transparent: &'a [u8],
    upper_transparent: &'a [Vec<u8>],
    climb: &'a [u8],
    strides: [isize; 3],
    grad_scale: [f32; 3],
    /// Lane constants of the eight-wide AVX2 batch (float32 bricks whose
    /// offsets fit in i32).
    #[cfg(target_arch = "x86_64")]
    batch8: Option<simd::Batch8>,
}

/// A ray in continuous voxel coordinates: the lattice point `k` is
/// `u = u0 + (k * dt) * du` per axis, with `u0 = (start - origin) / spacing` and
/// `du = dir / spacing` computed once per ray by the same operations everywhere,
/// so every renderer of the frame gets the same point bit for bit.
#[derive(Clone, Copy)]
struct VoxelRay {
    u0: [f64; 3],
    du: [f64; 3],
    /// `1 / du` (infinite on axes the ray does not move along); only used to
    /// find macrocell exits, never to place a sample.
    inv_du: [f64; 3],
}

/// Where a sample falls: cell index in the stored box and fraction per axis.
#[derive(Clone, Copy)]
struct Loc {
    l: [usize; 3],
    f: [f32; 3],
}

/// Pointers into the output buffers; each tile writes only its own pixels.
#[derive(Clone, Copy)]
struct Out {
    color: *mut f32,
    value: *mut f32,
    count: *mut u32,
}
// SAFETY: tiles are disjoint, so no two threads write the same element.
unsafe impl Send for Out {}
unsafe impl Sync for Out {}

impl<T: Voxel> Ctx<'_, T> {
    fn voxel_ray(&self, s: Vec3, d: Vec3) -> VoxelRay {
        let (sv, dv) = (s.to_array(), d.to_array());
        let mut r = VoxelRay { u0: [0.0; 3], du: [0.0; 3], inv_du: [0.0; 3] };
        for a in 0..3 {
            r.u0[a] = (sv[a] - self.origin[a]) * self.inv_spacing[a];
            r.du[a] = dv[a] * self.inv_spacing[a];
            r.inv_du[a] = 1.0 / r.du[a];
        }
        r
    }

    /// The lattice point `k` of a ray, in voxel coordinates.
    #[inline(always)]
    fn point(&self, r: &VoxelRay, k: u64) -> [f64; 3] {
        let t = (k as i64) as f64 * self.dt; // via i64: one instruction, k < 2^63
        [r.u0[0] + t * r.du[0], r.u0[1] + t * r.du[1], r.u0[2] + t * r.du[2]]
    }

    /// Cell index (clamped to the stored cells) and fraction of a point.
    #[inline(always)]
    fn locate(&self, u: [f64; 3]) -> Loc {
        let l = self.cell_of(u);
        Loc { l, f: self.fraction(u, l) }
    }

    /// Stored-box cell of a point.  Only points that passed the region test (on
    /// these same u values) are located, so stored_lo <= region.lo <= u <= last
    /// stored plane: truncation is floor, and only a point exactly on the last
    /// stored plane (the domain's closed far face) needs its cell clamped.
    #[inline(always)]
    fn cell_of(&self, u: [f64; 3]) -> [usize; 3] {
        let mut l = [0usize; 3];
        for a in 0..3 {
            // SAFETY: such u are finite and small.
            let t = unsafe { u[a].to_int_unchecked::<i32>() } as i64;
            let ig = if t > self.cell_hi[a] { self.cell_hi[a] } else { t };
            l[a] = (ig - self.stored_lo[a]) as usize;
        }
        l
    }

    /// Fractions of a point in its cell (1 on the clamped far face).
    #[inline(always)]
    fn fraction(&self, u: [f64; 3], l: [usize; 3]) -> [f32; 3] {
        [0, 1, 2].map(|a| (u[a] - (l[a] as i64 + self.stored_lo[a]) as f64) as f32)
    }

    #[inline(always)]
    fn local_offset(&self, l: [usize; 3]) -> isize {
        l[0] as isize * self.strides[0] + l[1] as isize * self.strides[1] + l[2] as isize * self.strides[2]
    }

    #[inline(always)]
    fn global(&self, l: [usize; 3]) -> [i64; 3] {
        [l[0] as i64 + self.stored_lo[0], l[1] as i64 + self.stored_lo[1], l[2] as i64 + self.stored_lo[2]]
    }

    #[inline(always)]
    fn value_at(&self, off: isize, f: [f32; 3]) -> f32 {
        let [sx, sy, sz] = self.strides;
        // SAFETY: `off` addresses a stored cell, whose 8 corners are stored.
        let c = unsafe {
            [
                self.data.at_offset(off),
                self.data.at_offset(off + sx),
                self.data.at_offset(off + sy),
                self.data.at_offset(off + sx + sy),
                self.data.at_offset(off + sz),
                self.data.at_offset(off + sx + sz),
                self.data.at_offset(off + sy + sz),
                self.data.at_offset(off + sx + sy + sz),
            ]
        };
        trilinear(c, f)
    }

    /// Central-difference gradient at a stored voxel (global index `g`, local
    /// offset `off`); one-sided only at the faces of the whole domain.
    #[inline(always)]
    fn voxel_gradient(&self, g: [i64; 3], off: isize) -> [f32; 3] {
        let mut out = [0.0f32; 3];
        for a in 0..3 {
            let s = self.strides[a];
            // SAFETY: the ghost check guarantees the neighbours inside the domain are stored.
            unsafe {
                out[a] = if g[a] == 0 {
                    (self.data.at_offset(off + s) - self.data.at_offset(off)) * 2.0
                } else if g[a] == self.dims[a] - 1 {
                    (self.data.at_offset(off) - self.data.at_offset(off - s)) * 2.0
                } else {
                    self.data.at_offset(off + s) - self.data.at_offset(off - s)
                } * self.grad_scale[a];
            }
        }
        out
    }

    fn gradient(&self, g: [i64; 3], off: isize, f: [f32; 3]) -> [f32; 3] {
        let [sx, sy, sz] = self.strides;
        let mut corners = [[0.0f32; 3]; 8];
        for (n, c) in corners.iter_mut().enumerate() {
            let (dx, dy, dz) = ((n & 1) as i64, ((n >> 1) & 1) as i64, ((n >> 2) & 1) as i64);
            let o = off + dx as isize * sx + dy as isize * sy + dz as isize * sz;
            *c = self.voxel_gradient([g[0] + dx, g[1] + dy, g[2] + dz], o);
        }
        let mut out = [0.0f32; 3];
        for (a, o) in out.iter_mut().enumerate() {
            *o = trilinear(
                [
                    corners[0][a], corners[1][a], corners[2][a], corners[3][a],
                    corners[4][a], corners[5][a], corners[6][a], corners[7][a],
                ],
                f,
            );
        }
        out
    }

    /// Range of lattice indices whose point lies in the region, or None.
    #[inline(always)]
    fn k_range(&self, r: &VoxelRay) -> Option<(u64, u64)> {
        let reg = &self.region;
        let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
        for a in 0..3 {
            let (ua, da) = (r.u0[a], r.du[a]);
            if da == 0.0 {
                // no slab on this axis: the start coordinate decides
                if !reg.contains_axis(a, ua) {
                    return None;
                }
            } else {
                // approximate is fine: the range is widened and its ends tested exactly
                let ta = (reg.lo[a] - ua) * r.inv_du[a];
                let tb = (reg.hi[a] - ua) * r.inv_du[a];
                t0 = t0.max(ta.min(tb));
                t1 = t1.min(ta.max(tb));
            }
        }
        if !(t0 <= t1 + self.dt) {
            return None;
        }
        let inside = |k: u64| {
            let u = self.point(r, k);
            reg.contains_axis(0, u[0]) && reg.contains_axis(1, u[1]) && reg.contains_axis(2, u[2])
        };
        // t0 >= 0, so `as` truncation is floor; + 2 covers ceil and the widening
        let mut k0 = floor_steps(t0 * self.inv_dt).saturating_sub(1);
        let mut k1 = floor_steps(t1 * self.inv_dt) + 2;
        while k0 <= k1 && !inside(k0) {
            k0 += 1;
        }
        while k1 > k0 && !inside(k1) {
            k1 -= 1;
        }
        (k0 <= k1 && inside(k0)).then_some((k0, k1))
    }

    /// Ray parameter where the ray leaves the pyramid cell of `level` holding
    /// macrocell `m` (per-axis indices; level 0 is the macrocell itself).
    #[inline(always)]
    fn cell_exit(&self, r: &VoxelRay, m: [usize; 3], level: u32) -> f64 {
        let mut t_exit = f64::INFINITY;
        let shift = self.shift + level;
        for a in 0..3 {
            let da = r.du[a];
            if da == 0.0 {
                continue;
            }
            let lo_plane = self.stored_lo[a] + (((m[a] >> level) as i64) << shift);
            let plane = if da > 0.0 { (lo_plane + (1 << shift)).min(self.plane_hi[a]) } else { lo_plane };
            t_exit = t_exit.min((plane as f64 - r.u0[a]) * r.inv_du[a]);
        }
        t_exit
    }

    /// Macrocell `mi` as the methods see it.
    #[inline(always)]
    fn cell(&self, mi: usize) -> Cell {
        // SAFETY: callers pass the index of a stored cell's macrocell (< dims).
        let (mm, tr) = unsafe { (*self.cells.minmax.get_unchecked(mi), *self.transparent.get_unchecked(mi)) };
        Cell { min: mm[0], max: mm[1], transparent: tr != 0 }
    }

    /// The lattice index to go on from after skipping the pyramid cell of
    /// `level` that holds macrocell `c`, from index `k` inside it: the first
    /// lattice point at or after the cell's exit, a hair short of it (the point
    /// landed on is classified by itself), and never `k` again.
    #[inline(always)]
    fn jump_from(&self, r: &VoxelRay, c: [usize; 3], level: u32, k: u64) -> u64 {
        self.land(self.cell_exit(r, c, level), k)
    }

    /// The first lattice index at or after ray parameter `t_exit`, a hair
    /// short of it, and never `k` (where the jump started) again.
    #[inline(always)]
    fn land(&self, t_exit: f64, k: u64) -> u64 {
        let x = t_exit * self.inv_dt - 1e-6;
        let f = floor_steps(x);
        let kn = f + (((f as i64) as f64) < x) as u64;
        kn.max(k + 1)
    }

    /// From transparent macrocell `c` (index `mi`) with no transparent pyramid
    /// cell above it, follow the ray from macrocell to macrocell (a 3D-DDA:
    /// next exit plane per axis, one add per cell) while the cells are alike;
    /// then land as [`Self::jump_from`] does at the entry of the first cell
    /// that is not (opaque somewhere, or the start of a longer jump, or past
    /// the stored box).  Near surfaces most jumps are such single cells, and a
    /// run of them costs a few adds each instead of a full jump each.  Every
    /// lattice point skipped lies in the closed box of a transparent cell the
    /// run crossed (a point on a face or edge between two is in both), so
    /// skipping it changes nothing.
    #[inline(always)]
    fn run_cells(&self, r: &VoxelRay, mut c: [usize; 3], mut mi: usize, k: u64) -> u64 {
        let cell = 1i64 << self.shift;
        let mstride = [1isize, self.mdims[0] as isize, (self.mdims[0] * self.mdims[1]) as isize];
        let mut t_next = [f64::INFINITY; 3];
        let mut t_step = [0.0f64; 3];
        let mut dir = [0isize; 3];
        for a in 0..3 {
            let da = r.du[a];
            if da == 0.0 {
                continue;
            }
            let lo_plane = self.stored_lo[a] + c[a] as i64 * cell;
            // (the last cell may be partial: its far plane is the stored box's)
            let plane = if da > 0.0 { (lo_plane + cell).min(self.plane_hi[a]) } else { lo_plane };
            t_next[a] = (plane as f64 - r.u0[a]) * r.inv_du[a];
            t_step[a] = cell as f64 * r.inv_du[a].abs();
            dir[a] = if da > 0.0 { 1 } else { -1 };
        }
        loop {
            let a = if t_next[0] <= t_next[1] {
                if t_next[0] <= t_next[2] { 0 } else { 2 }
            } else if t_next[1] <= t_next[2] {
                1
            } else {
                2
            };
            let t_exit = t_next[a];
            let n = c[a] as isize + dir[a];
            // SAFETY (climb): n in 0..mdims on every axis, so mi is a macrocell.
            if n < 0 || n >= self.mdims[a] as isize || {
                c[a] = n as usize;
                mi = (mi as isize + dir[a] * mstride[a]) as usize;
                unsafe { *self.climb.get_unchecked(mi) != 1 }
            } {
                return self.land(t_exit, k);
            }
            t_next[a] += t_step[a];
        }
    }

    /// Start marching a ray: its lattice range in the region, or the
    /// accumulator back untouched when no lattice point lies in it.
    #[inline(always)]
    fn start<A>(&self, s: Vec3, d: Vec3, acc: A) -> std::result::Result<March<A>, A> {
        let r = self.voxel_ray(s, d);
        match self.k_range(&r) {
            Some((k0, k1)) => Ok(March { r, k: k0, k1, samples: 0, acc }),
            None => Err(acc),
        }
    }

    /// One step of a march; true when the ray is finished.  With skipping, the
    /// macrocell holding point `k` is looked up: a cell the method may skip is
    /// jumped over (to the first lattice point at or after its exit, a hair
    /// short so the landing point is classified by itself), otherwise one batch
    /// of samples is taken.  `V`: the caller runs with AVX2 (1) or AVX-512 (2);
    /// float32 batches are then computed eight lanes wide, to the same bits.
    #[inline(always)]
    fn step<A: Accumulate, const SHADE: bool, const SKIP: bool, const V: u8>(&self, m: &mut March<A>) -> bool {
        let r = &m.r;
        let k = m.k;
        let acc = &mut m.acc;
        if SKIP {
            // the cell of point k alone (its fraction is only for the scalar batch)
            let l = self.cell_of(self.point(r, k));
            let c = [l[0] >> self.shift, l[1] >> self.shift, l[2] >> self.shift];
            let mi = c[0] + self.mdims[0] * (c[1] + self.mdims[1] * c[2]);
            if A::SKIPS_TRANSPARENT {
                // the level to jump from, precomputed per classification
                // SAFETY: stored cells map to macrocells < dims, so mi is in range.
                let lv = unsafe { *self.climb.get_unchecked(mi) };
                if lv > 0 {
                    m.k = if lv == 1 { self.run_cells(r, c, mi, k) } else { self.jump_from(r, c, lv as u32 - 1, k) };
                    return m.k > m.k1;
                }
            } else if acc.skip(self.cell(mi)) {
                // climb the pyramid while the enclosing cell is skippable too
                let mut level = 0usize;
                while level < self.cells.upper.len() {
                    let l = &self.cells.upper[level];
                    let ui = l.index_of(level, c);
                    let (mm, tr) = (l.minmax[ui], self.upper_transparent[level][ui]);
                    if !acc.skip(Cell { min: mm[0], max: mm[1], transparent: tr != 0 }) {
                        break;
                    }
                    level += 1;
                }
                m.k = self.jump_from(r, c, level as u32, k);
                return m.k > m.k1;
            }
        }
        // One fixed batch from here, even past the cell's exit: sampling a cell
        // the method could have skipped changes nothing (its samples are
        // transparent, not above the max, ...), and a fixed-length batch
        // without the exit computation renders ~8% faster than stopping at the
        // exit (benches/bench_vtk.py scene, one thread; two batches per step
        // are no faster).
        self.batch::<A, SHADE, V>(m)
    }

    /// One batch of up to [`BATCH`] samples from `m.k`; true when the ray is
    /// finished.
    #[inline(always)]
    fn batch<A: Accumulate, const SHADE: bool, const V: u8>(&self, m: &mut March<A>) -> bool {
        let r = &m.r;
        let k = m.k;
        let acc = &mut m.acc;
        let k_end = (k + BATCH as u64 - 1).min(m.k1);
        let todo = (k_end - k + 1) as usize;
        m.k = k_end + 1;
        #[cfg(target_arch = "x86_64")]
        if V >= 1 && T::IS_F32 && todo == BATCH {
            if let Some(b) = &self.batch8 {
                // SAFETY: V is 1 only in the AVX2 tile loop and 2 only in the
                // AVX-512 one; T is f32; points k..k+8 lie in the region, so in
                // stored cells.
                let data = self.data.as_ptr() as *const f32;
                let (vals, finite) = unsafe {
                    if V == 2 {
                        simd::values8_512(b, data, r.u0, r.du, k)
                    } else {
                        simd::values8(b, data, r.u0, r.du, k)
                    }
                };
                // Two loops over the lanes, each kept tight: merged into one (a
                // match per lane) the bench scene rendered ~3% slower.
                if let Some(ranges) = acc.opacity_table().and_then(|t| t.opaque_ranges()) {
                    // few opaque intervals: compare the values against them, and
                    // let the method classify the few samples inside exactly
                    // SAFETY: as above, AVX2 is present.
                    let mut todo_mask = unsafe { simd::within8(ranges, &vals) };
                    while todo_mask != 0 {
                        let i = todo_mask.trailing_zeros() as usize;
                        todo_mask &= todo_mask - 1;
                        let gradient = || {
                            let l = self.locate(self.point(r, k + i as u64));
                            self.gradient(self.global(l.l), self.local_offset(l.l), l.f)
                        };
                        if acc.sample(vals[i], gradient) {
                            m.samples += (finite & ((2u32 << i) - 1)).count_ones() as u64;
                            return true;
                        }
                    }
                    m.samples += finite.count_ones() as u64;
                    return m.k > m.k1;
                }
                let classified = acc.opacity_table().map(|t| {
                    // SAFETY: as above, AVX2 is present.
                    unsafe { simd::opaque8(t, &vals) }
                });
                let mut todo_mask = classified.as_ref().map_or(finite, |c| c.0);
                while todo_mask != 0 {
                    let i = todo_mask.trailing_zeros() as usize;
                    todo_mask &= todo_mask - 1;
                    let gradient = || {
                        let l = self.locate(self.point(r, k + i as u64));
                        self.gradient(self.global(l.l), self.local_offset(l.l), l.f)
                    };
                    let done = match &classified {
                        Some((_, e, f, a)) if SHADE => acc.blend((e[i] as usize, f[i]), a[i], gradient),
                        Some((_, e, f, a)) => acc.blend((e[i] as usize, f[i]), a[i], || [0.0; 3]),
                        None => acc.sample(vals[i], || [0.0; 3]),
                    };
                    if done {
                        m.samples += (finite & ((2u32 << i) - 1)).count_ones() as u64;
                        return true;
                    }
                }
                m.samples += finite.count_ones() as u64;
                return m.k > m.k1;
            }
        }
        // values of a batch first (independent, branch-free work the CPU can
        // overlap), then the method's sequential pass over them
        let mut vals = [0.0f32; BATCH];
        let mut locs = [Loc { l: [0; 3], f: [0.0; 3] }; BATCH];
        for i in 0..todo {
            let l = self.locate(self.point(r, k + i as u64));
            locs[i] = l;
            vals[i] = self.value_at(self.local_offset(l.l), l.f);
        }
        for i in 0..todo {
            let v = vals[i];
            if v.is_nan() {
                continue;
            }
            m.samples += 1;
            let done = if SHADE {
                let l = locs[i];
                acc.sample(v, || self.gradient(self.global(l.l), self.local_offset(l.l), l.f))
            } else {
                acc.sample(v, || [0.0; 3])
            };
            if done {
                return true;
            }
        }
        m.k > m.k1
    }
}

/// A ray being marched: its lattice, the next lattice index to look at, the
/// last one in the region, and what it has taken so far.
struct March<A> {
    r: VoxelRay,
    k: u64,
    k1: u64,
    samples: u64,
    acc: A,
}

/// The task shape for a view, and whether to walk its pixels column-major.
///
/// Neighbouring rays read the same cache lines when the step between them is
/// short in memory; tasks are therefore strips two pixels thick across the
/// whole rectangle along the screen direction whose pixel step moves least
/// through the voxel array (`right` or `up`, weighted by the strides), walked
/// along that direction, and the workers take neighbouring strips.  On the
/// benches/bench_vtk.py scene such strips render 10% faster than 16x16 tiles
/// (one thread, 512x512; 8% more than 256x4 tiles with two threads at
/// 1024x1024), and 20% faster when the view is turned so that the volume's x
/// axis runs up the screen.
fn auto_tile(frame: &RayFrame, spacing: &[f64; 3], strides: &[isize; 3], rect: Rect) -> ([u32; 2], bool) {
    const LONG: u32 = 4096;
    const SHORT: u32 = 2;
    let reach = |v: Vec3| {
        let v = v.to_array();
        (0..3).map(|a| (v[a] / spacing[a]).abs() * strides[a].unsigned_abs() as f64).sum::<f64>()
    };
    if reach(frame.right) <= reach(frame.up) {
        ([LONG.min(rect.width()).max(1), SHORT], false)
    } else {
        ([SHORT, LONG.min(rect.height()).max(1)], true)
    }
}

/// The pixels of `rect` whose rays can reach `region` (voxel coordinates of
/// `grid`): the bounding rectangle of the region box's projected corners, two
/// pixels wider on each side.  The projection of a box seen from outside is the
/// convex hull of its projected corners, so a pixel centre outside that
/// rectangle sees no point of the box; when the eye is not clearly outside (a
/// corner not in front of it), every pixel is kept.
fn ray_bounds(frame: &RayFrame, region: &Region, grid: &crate::volume::Grid, rect: Rect) -> Rect {
    let (mut x0, mut y0, mut x1, mut y1) = (f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
    for n in 0..8 {
        let c = [0, 1, 2].map(|a| {
            let u = if n >> a & 1 == 0 { region.lo[a] } else { region.hi[a] };
            grid.origin[a] + u * grid.spacing[a]
        });
        let Some((px, py)) = frame.project(Vec3::new(c[0], c[1], c[2])) else {
            return rect;
        };
        if !(px.is_finite() && py.is_finite()) {
            return rect;
        }
        (x0, y0, x1, y1) = (x0.min(px), y0.min(py), x1.max(px), y1.max(py));
    }
    let clamp = |v: f64, lo: u32, hi: u32| v.max(lo as f64).min(hi as f64) as u32;
    let (cx0, cx1) = (clamp((x0 - 2.0).floor(), rect.x0, rect.x1), clamp((x1 + 2.0).ceil(), rect.x0, rect.x1));
    let (cy0, cy1) = (clamp((y0 - 2.0).floor(), rect.y0, rect.y1), clamp((y1 + 2.0).ceil(), rect.y0, rect.y1));
    Rect::new(cx0, cy0, cx1.max(cx0), cy1.max(cy0))
}

/// `floor(x)` as a lattice index for `x >= 0` (0 below), through i64: one
/// conversion instruction where a u64 conversion needs a branchy sequence.
#[inline(always)]
fn floor_steps(x: f64) -> u64 {
    if x > 0.0 {
        (x as i64) as u64
    } else {
        0
    }
}

#[inline(always)]
fn lerp(a: f32, b: f32, f: f32) -> f32 {
    // exact at both ends: f = 0 gives a, f = 1 gives b
    a * (1.0 - f) + b * f
}

#[inline(always)]
fn trilinear(c: [f32; 8], f: [f32; 3]) -> f32 {
    let x00 = lerp(c[0], c[1], f[0]);
    let x10 = lerp(c[2], c[3], f[0]);
    let x01 = lerp(c[4], c[5], f[0]);
    let x11 = lerp(c[6], c[7], f[0]);
    lerp(lerp(x00, x10, f[1]), lerp(x01, x11, f[1]), f[2])
}

/// Render one brick into `params.rect`.
pub fn render<T: Voxel>(
    brick: &Brick<'_, T>,
    prepared: &Prepared<'_>,
    params: &RenderParams,
    control: &Control,
) -> Result<(PartialImage, RenderStats)> {
    let shade = params.shading.is_some() && params.method.info().uses_opacity;
    brick.check_ghosts(shade)?;
    if let Some(s) = &params.shading {
        s.validate()?;
    }
    if !(params.step > 0.0 && params.step.is_finite()) {
        return invalid(format!("step must be positive, got {}", params.step));
    }
    let frame = params.camera.frame(params.width, params.height)?;
    let r = params.rect;
    if r.x1 > params.width || r.y1 > params.height || r.x0 > r.x1 || r.y0 > r.y1 {
        return invalid(format!(
            "image rectangle {:?} does not fit in a {}x{} image",
            (r.x0, r.y0, r.x1, r.y1),
            params.width,
            params.height
        ));
    }
    if matches!(params.tile, Some(t) if t[0] == 0 || t[1] == 0) {
        return invalid("tile size must be positive");
    }
    if let Some(et) = params.early_termination {
        if !(et > 0.0 && et <= 1.0) {
            return invalid(format!("early termination threshold must be in (0, 1], got {et}"));
        }
    }
    let cells_expected = MacrocellGrid::dims_for(brick.data.shape(), prepared.cells.shift);
    let cl = prepared.classes;
    if prepared.cells.dims != cells_expected
        || cl.transparent.len() != prepared.cells.len()
        || cl.climb.len() != prepared.cells.len()
        || cl.upper.len() != prepared.cells.upper.len()
    {
        return Err(Error::Shape("macrocell grid does not belong to this brick".into()));
    }

    let g = &brick.grid;
    let mut region = Region::owned_voxels(g, &brick.owned);
    if let Some((lo, hi)) = params.crop {
        let to_voxel = |p: [f64; 3]| [0, 1, 2].map(|a| (p[a] - g.origin[a]) / g.spacing[a]);
        region = region.crop(to_voxel(lo), to_voxel(hi));
    }
    let dt = params.step * g.min_spacing();
    let kind = params.method.info().partial;
    let mut image = PartialImage::new(params.width, params.height, r, kind);
    let stats_samples = AtomicU64::new(0);
    let stats_rays = AtomicU64::new(0);
    let ([tw, th], col_major) = match params.tile {
        Some(t) => (t, false),
        None => auto_tile(&frame, &g.spacing, &brick.data.strides(), r),
    };
    let tiles: Vec<Rect> = (r.y0..r.y1)
        .step_by(th as usize)
        .flat_map(|y| {
            (r.x0..r.x1)
                .step_by(tw as usize)
                .map(move |x| Rect::new(x, y, (x + tw).min(r.x1), (y + th).min(r.y1)))
        })
        .collect();
    control.tiles_total.store(tiles.len(), Ordering::Relaxed);
    control.tiles_done.store(0, Ordering::Relaxed);
    if region.is_empty() || r.is_empty() {
        return Ok((image, RenderStats { tiles: tiles.len() as u64, ..Default::default() }));
    }

    let s = brick.data.shape();
    let inv_spacing = [1.0 / g.spacing[0], 1.0 / g.spacing[1], 1.0 / g.spacing[2]];
    #[allow(unused_mut)] // set below on x86-64 only
    let mut ctx = Ctx {
        data: brick.data,
        region,
        frame,
        dt,
        inv_dt: 1.0 / dt,
        origin: g.origin,
        inv_spacing,
        dims: [g.dims[0] as i64, g.dims[1] as i64, g.dims[2] as i64],
        stored_lo: [brick.stored.lo[0] as i64, brick.stored.lo[1] as i64, brick.stored.lo[2] as i64],
        cell_hi: [
            (brick.stored.lo[0] + s[0] - 2) as i64,
            (brick.stored.lo[1] + s[1] - 2) as i64,
            (brick.stored.lo[2] + s[2] - 2) as i64,
        ],
        plane_hi: [
            (brick.stored.lo[0] + s[0] - 1) as i64,
            (brick.stored.lo[1] + s[1] - 1) as i64,
            (brick.stored.lo[2] + s[2] - 1) as i64,
        ],
        shift: prepared.cells.shift,
        mdims: prepared.cells.dims,
        cells: prepared.cells,
        transparent: &prepared.classes.transparent,
        upper_transparent: &prepared.classes.upper,
        climb: &prepared.classes.climb,
        strides: brick.data.strides(),
        grad_scale: [
            (0.5 / g.spacing[0]) as f32,
            (0.5 / g.spacing[1]) as f32,
            (0.5 / g.spacing[2]) as f32,
        ],
        #[cfg(target_arch = "x86_64")]
        batch8: None,
    };
    #[cfg(target_arch = "x86_64")]
    if T::IS_F32 {
        ctx.batch8 = simd::Batch8::new(dt, ctx.cell_hi, ctx.stored_lo, s, ctx.strides);
    }
    let out = image.out_ptrs();
    let threshold = params.early_termination.unwrap_or(f32::INFINITY);
    let shading = params.shading.unwrap_or_default();

    let cull = ray_bounds(&ctx.frame, &region, g, r);
    let job = TileJob { ctx: &ctx, params, table: prepared.table, out, rect: r, cull, col_major, shade, threshold, shading };
    let isa = isa();
    // Tiles are taken in scan order from one shared counter, so the tiles being
    // rendered at any moment are neighbours and share the voxels they touch in
    // the last-level cache (splitting the list in halves, as a parallel iterator
    // does, sends the threads to distant parts of the volume).
    let next = AtomicUsize::new(0);
    let workers = rayon::current_num_threads().min(tiles.len()).max(1);
    let t0 = std::time::Instant::now();
    let profiles: Vec<WorkerProfile> = (0..workers)
        .into_par_iter()
        .map(|_| {
            let mut p = WorkerProfile::default();
            loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= tiles.len() || control.cancel.load(Ordering::Relaxed) {
                    break;
                }
                let start = t0.elapsed().as_nanos() as u64;
                let (samples, rays) = job.run(&tiles[i], isa);
                let end = t0.elapsed().as_nanos() as u64;
                if p.tasks == 0 {
                    p.first_ns = start;
                }
                p.tasks += 1;
                p.busy_ns += end - start;
                p.last_ns = end;
                stats_samples.fetch_add(samples, Ordering::Relaxed);
                stats_rays.fetch_add(rays, Ordering::Relaxed);
                control.tiles_done.fetch_add(1, Ordering::Relaxed);
            }
            p
        })
        .collect();
    let wall_ns = t0.elapsed().as_nanos() as u64;
    if control.cancel.load(Ordering::Relaxed) {
        return Err(Error::Cancelled);
    }
    image.update_bbox();
    Ok((
        image,
        RenderStats {
            samples: stats_samples.into_inner(),
            rays: stats_rays.into_inner(),
            tiles: tiles.len() as u64,
            wall_ns,
            workers: profiles,
        },
    ))
}

/// Which instruction set the tile loop is compiled for.  The results are the
/// same bit for bit (IEEE operations, no fused multiply-add is ever formed); the
/// wider encodings only run faster.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    Baseline,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    /// AVX2 plus 512-bit double-precision lanes for placing a batch's points.
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

/// The instruction set in use: the widest the CPU has, unless the environment
/// variable `DIAPHANE_ISA` asks for `baseline` (the portable path) or `avx2`.
pub fn isa() -> Isa {
    static ISA: std::sync::OnceLock<Isa> = std::sync::OnceLock::new();
    *ISA.get_or_init(|| {
        let asked = std::env::var("DIAPHANE_ISA").unwrap_or_default();
        if asked == "baseline" {
            return Isa::Baseline;
        }
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            if has!("avx2") && has!("bmi2") {
                if asked != "avx2" && has!("avx512f") && has!("avx512vl") && has!("avx512dq") {
                    return Isa::Avx512;
                }
                return Isa::Avx2;
            }
        }
        Isa::Baseline
    })
}

/// Everything a tile needs; `run` renders one tile and returns (samples, rays hit).
struct TileJob<'a, T> {
    ctx: &'a Ctx<'a, T>,
    params: &'a RenderParams,
    table: &'a Table,
    out: Out,
    rect: Rect,
    /// Pixels outside this rectangle miss the region (see [`ray_bounds`]).
    cull: Rect,
    /// Walk a tile's pixels column by column (tall tiles, see [`auto_tile`]).
    col_major: bool,
    shade: bool,
    threshold: f32,
    shading: Shading,
}

// SAFETY: Out points into disjoint pixels per tile; the rest is shared read-only.
unsafe impl<T: Sync> Sync for TileJob<'_, T> {}

impl<T: Voxel> TileJob<'_, T> {
    fn run(&self, tile: &Rect, isa: Isa) -> (u64, u64) {
        match isa {
            Isa::Baseline => self.tile::<0>(tile),
            #[cfg(target_arch = "x86_64")]
            // SAFETY: isa() returns Avx2 only when the CPU has the features.
            Isa::Avx2 => unsafe { self.tile_avx2(tile) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: isa() returns Avx512 only when the CPU has the features.
            Isa::Avx512 => unsafe { self.tile_avx512(tile) },
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx,avx2,bmi1,bmi2,lzcnt,popcnt")]
    unsafe fn tile_avx2(&self, tile: &Rect) -> (u64, u64) {
        self.tile::<1>(tile)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx,avx2,bmi1,bmi2,lzcnt,popcnt,avx512f,avx512vl,avx512dq")]
    unsafe fn tile_avx512(&self, tile: &Rect) -> (u64, u64) {
        self.tile::<2>(tile)
    }

    /// One tile; `V`: compiled for 0 the baseline, 1 AVX2, 2 AVX-512 (see [`Ctx::step`]).
    #[inline(always)]
    fn tile<const V: u8>(&self, tile: &Rect) -> (u64, u64) {
        let out = self.out;
        let (shade, threshold, shading) = (self.shade, self.threshold, self.shading);
        // SAFETY (stores): every index passed to a store is a pixel of this
        // tile inside the rect, written by this thread only.
        match self.params.method {
            Method::Composite => {
                let make = |d: Vec3| Composite {
                    table: self.table,
                    shading: shade.then(|| (shading, [-d.x as f32, -d.y as f32, -d.z as f32])),
                    threshold,
                    rgb: [0.0; 3],
                    alpha: 0.0,
                };
                let store = |idx: usize, acc: &Composite| unsafe {
                    let c = out.color.add(idx * 4);
                    *c = acc.rgb[0];
                    *c.add(1) = acc.rgb[1];
                    *c.add(2) = acc.rgb[2];
                    *c.add(3) = acc.alpha;
                };
                if shade {
                    self.rays::<_, true, V>(tile, make, store)
                } else {
                    self.rays::<_, false, V>(tile, make, store)
                }
            }
            Method::Maximum => self.rays::<_, false, V>(
                tile,
                |_| Maximum { value: f32::NEG_INFINITY, count: 0 },
                |idx, acc: &Maximum| unsafe { store_scalar(out, idx, acc.value, acc.count) },
            ),
            Method::Minimum => self.rays::<_, false, V>(
                tile,
                |_| Minimum { value: f32::INFINITY, count: 0 },
                |idx, acc: &Minimum| unsafe { store_scalar(out, idx, acc.value, acc.count) },
            ),
            Method::Average => self.rays::<_, false, V>(
                tile,
                |_| Average { sum: 0.0, count: 0 },
                |idx, acc: &Average| unsafe { store_scalar(out, idx, acc.sum as f32, acc.count) },
            ),
        }
    }

    /// March the rays of a tile; `make` gives a ray's
    /// fresh accumulator from its direction, `store` writes a finished one.
    #[inline(always)]
    fn rays<A: Accumulate, const SHADE: bool, const V: u8>(
        &self,
        tile: &Rect,
        make: impl Fn(Vec3) -> A,
        store: impl Fn(usize, &A),
    ) -> (u64, u64) {
        if self.params.skipping {
            self.rays_with::<A, SHADE, true, V>(tile, make, store)
        } else {
            self.rays_with::<A, SHADE, false, V>(tile, make, store)
        }
    }

    #[inline(always)]
    fn rays_with<A: Accumulate, const SHADE: bool, const SKIP: bool, const V: u8>(
        &self,
        tile: &Rect,
        make: impl Fn(Vec3) -> A,
        store: impl Fn(usize, &A),
    ) -> (u64, u64) {
        let (ctx, r, cull) = (self.ctx, self.rect, self.cull);
        let rw = r.width() as usize;
        let (mut samples, mut rays) = (0u64, 0u64);
        let col_major = self.col_major;
        let (outer, inner) =
            if col_major { (tile.x0..tile.x1, tile.y0..tile.y1) } else { (tile.y0..tile.y1, tile.x0..tile.x1) };
        for o in outer {
            for i in inner.clone() {
                let (px, py) = if col_major { (o, i) } else { (i, o) };
                let idx = (py - r.y0) as usize * rw + (px - r.x0) as usize;
                if px < cull.x0 || px >= cull.x1 || py < cull.y0 || py >= cull.y1 {
                    store(idx, &make(ctx.frame.forward));
                    continue;
                }
                let (st, d) = ctx.frame.ray(px, py);
                match ctx.start(st, d, make(d)) {
                    Ok(mut m) => {
                        while !ctx.step::<A, SHADE, SKIP, V>(&mut m) {}
                        samples += m.samples;
                        rays += 1;
                        store(idx, &m.acc);
                    }
                    Err(acc) => store(idx, &acc),
                }
            }
        }
        (samples, rays)
    }
}

/// # Safety
/// `idx` must be a pixel of the output rectangle written by one thread only.
#[inline(always)]
unsafe fn store_scalar(out: Out, idx: usize, value: f32, count: u32) {
    *out.value.add(idx) = value;
    *out.count.add(idx) = count;
}

impl PartialImage {
    fn out_ptrs(&mut self) -> Out {
        match &mut self.data {
            PartialData::Color(c) => Out {
                color: c.as_mut_ptr(),
                value: std::ptr::null_mut(),
                count: std::ptr::null_mut(),
            },
            PartialData::Scalar { value, count } => Out {
                color: std::ptr::null_mut(),
                value: value.as_mut_ptr(),
                count: count.as_mut_ptr(),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Projection;
    use crate::volume::Grid;

    /// Whether the ray `s + t d`, t >= 0, meets the closed world box [lo, hi].
    fn meets(s: Vec3, d: Vec3, lo: [f64; 3], hi: [f64; 3]) -> bool {
        let (s, d) = (s.to_array(), d.to_array());
        let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
        for a in 0..3 {
            if d[a] == 0.0 {
                if s[a] < lo[a] || s[a] > hi[a] {
                    return false;
                }
                continue;
            }
            let (ta, tb) = ((lo[a] - s[a]) / d[a], (hi[a] - s[a]) / d[a]);
            t0 = t0.max(ta.min(tb));
            t1 = t1.min(ta.max(tb));
        }
        t0 <= t1
    }

    #[test]
    fn culled_pixels_never_meet_the_region() {
        let grid = Grid { dims: [40, 30, 20], spacing: [0.5, 1.0, 2.0], origin: [-3.0, 1.0, 0.5] };
        let region = Region { lo: [4.0, 0.0, 3.0], hi: [30.0, 29.0, 19.0], hi_closed: [false, true, true] };
        let lo = [0, 1, 2].map(|a| grid.origin[a] + region.lo[a] * grid.spacing[a]);
        let hi = [0, 1, 2].map(|a| grid.origin[a] + region.hi[a] * grid.spacing[a]);
        let centre = Vec3::new((lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0, (lo[2] + hi[2]) / 2.0);
        let (w, h) = (61, 47);
        let mut culled_some = false;
        for (i, eye) in [(-60.0, 10.0, 30.0), (5.0, -80.0, -20.0), (0.0, 15.0, 20.0), (40.0, 40.0, 90.0)]
            .into_iter()
            .enumerate()
        {
            for projection in [Projection::Perspective { fov_deg: 25.0 + 10.0 * i as f64 }, Projection::Orthographic { view_height: 30.0 }] {
                let camera = Camera {
                    position: Vec3::new(eye.0, eye.1, eye.2),
                    focal_point: centre,
                    view_up: Vec3::new(0.0, 0.0, 1.0),
                    projection,
                };
                let frame = camera.frame(w, h).unwrap();
                let rect = Rect::new(3, 2, w - 1, h);
                let cull = ray_bounds(&frame, &region, &grid, rect);
                assert!(cull.x0 >= rect.x0 && cull.x1 <= rect.x1 && cull.y0 >= rect.y0 && cull.y1 <= rect.y1);
                for py in rect.y0..rect.y1 {
                    for px in rect.x0..rect.x1 {
                        let inside = px >= cull.x0 && px < cull.x1 && py >= cull.y0 && py < cull.y1;
                        let (s, d) = frame.ray(px, py);
                        if !inside {
                            culled_some = true;
                            assert!(!meets(s, d, lo, hi), "pixel ({px}, {py}) culled but its ray meets the region");
                        }
                    }
                }
            }
        }
        assert!(culled_some, "the views were chosen so that some pixels miss the region");
    }
}

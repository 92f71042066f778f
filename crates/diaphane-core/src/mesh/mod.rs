//! Cell projection of unstructured meshes in visibility order.
//!
//! ## About this technique
//!
//! The mesh is a set of tetrahedra (other cell types are split into
//! tetrahedra before they get here, consistently across shared faces).  A
//! frame projects every cell onto the pixels whose rays cross it and
//! integrates each ray's segment through the cell exactly in the continuous
//! model (DESIGN §6, [`integrate`]): the value is linear along the segment,
//! so its front value, back value and length determine its colour and
//! opacity, with no sampling step.  Segments are composited front to back, so
//! the cells must be drawn in visibility order: a cell may be drawn once every
//! cell in front of it along any ray it shares is drawn.  [`graph`] builds
//! that order as a directed acyclic graph (face adjacency oriented by the eye,
//! as in MPVO, plus exact per-pixel edges across gaps for non-convex meshes;
//! cycles are found and drawn by per-pixel sorting); [`parallel`] executes it
//! on all threads from a ready list.  Coverage is decided with exact
//! predicates ([`project`]), so a ray through a shared face or edge is
//! counted once, and the image is the same bit for bit for any number of
//! threads and for any sub-rectangle rendered alone.
//!
//! Methods follow the ray caster's registry: `composite` integrates colour
//! and opacity; `mip` and `minip` take the maximum and minimum of the linear
//! field along the ray (the larger or smaller end of each segment); `average`
//! is the length-weighted mean `∫ v ds / ∫ ds` (the ray caster's mean of
//! samples as the step goes to zero).  The projections carry a value and a
//! count per pixel like the ray caster's partial images, so the same finish
//! step applies.

pub mod integrate;
mod fastmath;
mod graph;
pub mod parallel;
pub mod predicates;
mod project;
pub mod tetra;
mod view;

use std::sync::atomic::{AtomicU32, AtomicU64, AtomicUsize, Ordering};
use std::time::Instant;

use rayon::prelude::*;

pub use integrate::Continuous;
pub use parallel::{ThreadProfile, HISTOGRAM_BINS};
pub use project::Segment;
pub use tetra::{TetMesh, Values};

use crate::scene::camera::Camera;
use crate::error::{invalid, Error, Result};
use crate::image::{PartialData, PartialImage, Rect};
use crate::backend::Control;
use crate::cpu::Isa;
use crate::scene::methods::Method;
use crate::scene::transfer::TransferFunction;
use graph::Graph;
use parallel::{Outcome, Round};
use project::{CellRaster, View};

/// Everything about a mesh frame except the mesh.
#[derive(Debug, Clone)]
pub struct MeshParams {
    pub camera: Camera,
    pub width: u32,
    pub height: u32,
    pub rect: Rect,
    pub method: Method,
    /// World length over which the transfer function's opacity applies.
    pub unit_distance: f64,
    /// Stop adding to a pixel once its opacity reaches this; `None`: exact.
    pub early_termination: Option<f32>,
    /// World-space `(point, normal)` planes: each ray keeps the part of it on
    /// the non-negative side of every plane (DESIGN §6; a crop box comes as
    /// six of them), at most [`MAX_PLANES`].
    pub clip_planes: Vec<([f64; 3], [f64; 3])>,
}

/// The most planes a mesh render takes: six clip planes and a crop box's six.
pub const MAX_PLANES: usize = 12;

#[derive(Debug, Clone, Default)]
pub struct MeshStats {
    pub cells: usize,
    /// Cells whose projection meets the rectangle in front of the eye.
    pub kept: usize,
    pub segments: u64,
    pub face_edges: usize,
    pub gap_edges: usize,
    pub boundary_fragments: usize,
    /// Cells skipped because every pixel they may cover was already opaque
    /// (early termination, [`Tiles`]).
    pub hidden: usize,
    /// Strongly connected components of more than one cell, their cells, the largest.
    pub cycles: usize,
    pub cycle_cells: usize,
    pub largest_cycle: usize,
    /// Graph construction (part of every thread's start-up), nanoseconds.
    pub setup_ns: u64,
    pub wall_ns: u64,
    pub threads: Vec<ThreadProfile>,
}

/// Per-pixel accumulators of a method, written with relaxed atomics (see
/// [`parallel`] for why no two threads write one pixel at once).
enum Accum {
    Color { px: Vec<AtomicU32>, cont: Continuous, threshold: f32, tiles: Tiles },
    Extreme { value: Vec<AtomicU32>, count: Vec<AtomicU32>, max: bool },
    Average { sum_vl: Vec<AtomicU64>, sum_l: Vec<AtomicU64>, sum_v: Vec<AtomicU64>, count: Vec<AtomicU32> },
}

/// Early termination by tiles: per tile of `TILE`² pixels of the rect, how
/// many of its pixels are still live (opacity below the threshold).  A cell
/// whose box lies on tiles with none live cannot add to any pixel, so it is
/// skipped before its set-up (a third of the cells of a typical frame lie
/// wholly behind opaque pixels).  A count only falls, once per pixel, when
/// the composite that takes the pixel past the threshold is written; a
/// pixel a cell may cover is written only by cells before it or after it in
/// the graph, so a count a cell reads as zero is zero for every pixel it
/// covers, whichever cells run beside it.  The image is the same bit for
/// bit: the skipped pixels are the ones the per-pixel test skips.
struct Tiles {
    live: Vec<AtomicU32>,
    /// Tiles per row of the rect, and the rect's width in pixels.  No tile
    /// when early termination is off: nothing is ever skipped.
    across: usize,
    width: usize,
}

const TILE_SHIFT: u32 = 3;
const TILE: usize = 1 << TILE_SHIFT;

impl Tiles {
    fn new(rect: Rect, threshold: f32) -> Tiles {
        let (w, h) = (rect.width() as usize, rect.height() as usize);
        let on = threshold.is_finite();
        let (across, down) = if on { (w.div_ceil(TILE), h.div_ceil(TILE)) } else { (0, 0) };
        // every pixel starts transparent: live where 0 is below the threshold
        let start = (0.0 < threshold) as usize;
        let live = (0..across * down)
            .map(|k| {
                let (tx, ty) = (k % across, k / across);
                let cols = TILE.min(w - tx * TILE);
                let rows = TILE.min(h - ty * TILE);
                AtomicU32::new((start * cols * rows) as u32)
            })
            .collect();
        Tiles { live, across, width: w }
    }

    /// Pixel `i` of the rect has just become opaque.
    #[inline(always)]
    fn retire(&self, i: usize) {
        if !self.live.is_empty() {
            let (x, y) = (i % self.width, i / self.width);
            self.live[(y >> TILE_SHIFT) * self.across + (x >> TILE_SHIFT)].fetch_sub(1, Ordering::Relaxed);
        }
    }

    /// Whether no pixel of `bb` (image pixels, within `rect`) is live.
    #[inline(always)]
    fn all_dead(&self, rect: Rect, bb: Rect) -> bool {
        if self.live.is_empty() {
            return false;
        }
        let tx0 = ((bb.x0 - rect.x0) >> TILE_SHIFT) as usize;
        let tx1 = ((bb.x1 - 1 - rect.x0) >> TILE_SHIFT) as usize;
        let ty0 = ((bb.y0 - rect.y0) >> TILE_SHIFT) as usize;
        let ty1 = ((bb.y1 - 1 - rect.y0) >> TILE_SHIFT) as usize;
        (ty0..=ty1).all(|ty| self.live[ty * self.across + tx0..=ty * self.across + tx1].iter().all(|c| c.load(Ordering::Relaxed) == 0))
    }
}

fn f32s(n: usize, v: f32) -> Vec<AtomicU32> {
    (0..n).into_par_iter().map(|_| AtomicU32::new(v.to_bits())).collect()
}

fn f64s(n: usize) -> Vec<AtomicU64> {
    (0..n).into_par_iter().map(|_| AtomicU64::new(0f64.to_bits())).collect()
}

#[inline(always)]
fn ld(a: &AtomicU32) -> f32 {
    f32::from_bits(a.load(Ordering::Relaxed))
}

#[inline(always)]
fn st(a: &AtomicU32, v: f32) {
    a.store(v.to_bits(), Ordering::Relaxed)
}

#[inline(always)]
fn add64(a: &AtomicU64, v: f64) {
    a.store((f64::from_bits(a.load(Ordering::Relaxed)) + v).to_bits(), Ordering::Relaxed)
}

impl Accum {
    fn new(rect: Rect, p: &MeshParams, tf: &TransferFunction) -> Result<Accum> {
        let n = rect.area();
        let threshold = p.early_termination.unwrap_or(f32::INFINITY);
        Ok(match p.method {
            Method::Composite => Accum::Color {
                px: f32s(4 * n, 0.0),
                cont: Continuous::new(tf, p.unit_distance)?,
                threshold,
                tiles: Tiles::new(rect, threshold),
            },
            Method::Maximum | Method::Minimum => Accum::Extreme {
                value: f32s(n, 0.0),
                count: f32s(n, 0.0),
                max: p.method == Method::Maximum,
            },
            Method::Average => Accum::Average { sum_vl: f64s(n), sum_l: f64s(n), sum_v: f64s(n), count: f32s(n, 0.0) },
        })
    }

    /// Whether pixel `i` still takes segments (composite: its opacity is
    /// below the early-termination threshold, the test [`Self::apply`] makes).
    #[inline(always)]
    fn live(&self, i: usize) -> bool {
        match self {
            Accum::Color { px, threshold, .. } => ld(&px[4 * i + 3]) < *threshold,
            _ => true,
        }
    }

    /// Add segment `s` behind what pixel `i` holds.
    #[inline(always)]
    fn apply(&self, i: usize, s: &Segment) {
        match self {
            Accum::Color { px, cont, threshold, tiles } => {
                let a = ld(&px[4 * i + 3]);
                if a >= *threshold || !(s.length > 0.0) {
                    return;
                }
                let (rgb, alpha) = cont.segment_inline(s.v0, s.v1, s.length);
                composite(px, tiles, *threshold, i, a, rgb, alpha);
            }
            Accum::Extreme { value, count, max } => {
                let v = if *max { s.v0.max(s.v1) } else { s.v0.min(s.v1) } as f32;
                let c = count[i].load(Ordering::Relaxed);
                let old = ld(&value[i]);
                st(&value[i], if c == 0 { v } else if *max { old.max(v) } else { old.min(v) });
                count[i].store(c + 1, Ordering::Relaxed);
            }
            Accum::Average { sum_vl, sum_l, sum_v, count } => {
                let mid = 0.5 * (s.v0 + s.v1);
                add64(&sum_vl[i], s.length * mid);
                add64(&sum_l[i], s.length);
                add64(&sum_v[i], mid);
                count[i].store(count[i].load(Ordering::Relaxed) + 1, Ordering::Relaxed);
            }
        }
    }

    fn into_image(self, width: u32, height: u32, rect: Rect) -> PartialImage {
        let data = match self {
            Accum::Color { px, .. } => PartialData::Color(px.into_par_iter().map(|a| f32::from_bits(a.into_inner())).collect()),
            Accum::Extreme { value, count, max } => {
                let count: Vec<u32> = count.into_par_iter().map(|a| a.into_inner()).collect();
                let empty = if max { f32::NEG_INFINITY } else { f32::INFINITY };
                let value = value
                    .into_par_iter()
                    .zip(count.par_iter())
                    .map(|(v, &c)| if c == 0 { empty } else { f32::from_bits(v.into_inner()) })
                    .collect();
                PartialData::Scalar { value, count }
            }
            Accum::Average { sum_vl, sum_l, sum_v, count } => {
                let count: Vec<u32> = count.into_par_iter().map(|a| a.into_inner()).collect();
                let value = (0..count.len())
                    .into_par_iter()
                    .map(|i| {
                        let c = count[i];
                        if c == 0 {
                            return 0.0;
                        }
                        let l = f64::from_bits(sum_l[i].load(Ordering::Relaxed));
                        let mean = if l > 0.0 {
                            f64::from_bits(sum_vl[i].load(Ordering::Relaxed)) / l
                        } else {
                            f64::from_bits(sum_v[i].load(Ordering::Relaxed)) / c as f64
                        };
                        // the value the finish step divides by the count
                        (mean * c as f64) as f32
                    })
                    .collect();
                PartialData::Scalar { value, count }
            }
        };
        let mut im = PartialImage { width, height, rect, data, bbox: None };
        im.update_bbox();
        im
    }
}

/// Render `mesh` into `params.rect` of the image.  Runs on the current rayon
/// pool; `control.cancel` stops it (returns [`Error::Cancelled`]).
pub fn render(mesh: &TetMesh, tf: &TransferFunction, params: &MeshParams, control: &Control) -> Result<(PartialImage, MeshStats)> {
    let frame = params.camera.frame(params.width, params.height)?;
    let r = params.rect;
    if r.is_empty() || r.x1 > params.width || r.y1 > params.height {
        return invalid(format!(
            "rect {:?} must be a non-empty part of the {}x{} image",
            (r.x0, r.y0, r.x1, r.y1),
            params.width,
            params.height
        ));
    }
    if !(params.unit_distance > 0.0 && params.unit_distance.is_finite()) {
        return invalid(format!("unit_distance must be a positive length, got {}", params.unit_distance));
    }
    crate::cpu::clip::check_planes(&params.clip_planes, MAX_PLANES, " (crop included)")?;
    let start = Instant::now();
    let accum = Accum::new(r, params, tf)?;
    let mut view = View::new(mesh, &frame, r);
    view.clip_to(&frame, &params.clip_planes);
    let g = Graph::build(mesh, &view);
    let mut stats = MeshStats {
        cells: mesh.len(),
        kept: g.kept,
        face_edges: g.face_edges,
        gap_edges: g.gap_edge_count(),
        boundary_fragments: g.boundary_fragments,
        setup_ns: start.elapsed().as_nanos() as u64,
        ..Default::default()
    };
    control.tiles_total.store(g.kept, Ordering::Relaxed);
    control.tiles_done.store(0, Ordering::Relaxed);
    let isa = crate::cpu::isa();
    let hidden = AtomicUsize::new(0);
    let draw_cell = |t: u32| -> u64 {
        // NaN bounds: a NaN value, the cell is transparent
        let (lo, hi) = mesh.value_bounds(t as usize);
        if lo.is_nan() {
            return 0;
        }
        let mut piece = None;
        if let Accum::Color { cont, tiles, .. } = &accum {
            // a cell whose values all have zero opacity adds nothing to any
            // pixel: skip its coverage and integration (the graph still
            // releases its successors)
            if cont.transparent(lo, hi) {
                return 0;
            }
            // no pixel it may cover is live: skip its set-up too
            let Some(bb) = CellRaster::bbox_of_cell(&view, mesh, t as usize) else { return 0 };
            if tiles.all_dead(view.rect, bb) {
                debug_assert!(
                    {
                        let mut live = false;
                        CellRaster::new(&view, mesh, t as usize).raster_live(&view, |i| accum.live(i), |_, _| live = true);
                        !live
                    },
                    "cell {t} was taken as hidden but covers a live pixel"
                );
                hidden.fetch_add(1, Ordering::Relaxed);
                return 0;
            }
            piece = cont.piece_holding(lo, hi);
        }
        draw(isa, &view, mesh, t as usize, piece, &accum)
    };
    let round = Round { sources: &g.sources, indegree: &g.indegree, total: g.kept, start, first_round: true, control };
    let outcome = parallel::run(&round, &mut stats.threads, draw_cell, |t, f| g.successors(mesh, t, f));
    match outcome {
        Outcome::Finished => {}
        Outcome::Cancelled => return Err(Error::Cancelled),
        Outcome::Stalled => {
            draw_cycles(mesh, &view, &g, &accum, start, control, &mut stats)?;
        }
    }
    stats.wall_ns = start.elapsed().as_nanos() as u64;
    stats.hidden = hidden.into_inner();
    stats.segments = stats.threads.iter().map(|p| p.segments).sum();
    for p in &mut stats.threads {
        p.close(stats.wall_ns);
    }
    Ok((accum.into_image(params.width, params.height, r), stats))
}

/// Draw cell `t` into `accum`; returns the segments drawn.  `piece`: the
/// transfer function's piece that holds all of the cell's values, if one
/// does ([`Continuous::piece_holding`]).  The wider instruction sets give
/// the same result bit for bit (IEEE operations, no fused multiply-add is
/// formed, as for the ray caster's variants).
fn draw(isa: Isa, view: &View, mesh: &TetMesh, t: usize, piece: Option<usize>, accum: &Accum) -> u64 {
    match isa {
        Isa::Baseline => draw_in(view, mesh, t, piece, accum),
        #[cfg(target_arch = "x86_64")]
        // SAFETY: isa() returns these only when the CPU has AVX2 and BMI2.
        Isa::Avx2 | Isa::Avx512 => unsafe { draw_avx2(view, mesh, t, piece, accum) },
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx,avx2,bmi1,bmi2,lzcnt,popcnt")]
unsafe fn draw_avx2(view: &View, mesh: &TetMesh, t: usize, piece: Option<usize>, accum: &Accum) -> u64 {
    draw_in(view, mesh, t, piece, accum)
}

#[inline(always)]
fn draw_in(view: &View, mesh: &TetMesh, t: usize, piece: Option<usize>, accum: &Accum) -> u64 {
    let cell = CellRaster::new(view, mesh, t);
    let mut n = 0u64;
    if let Accum::Color { px, cont, threshold, tiles } = accum {
        // a cell gives each pixel one segment at most, so its segments can
        // be integrated in lanes before any is composited
        let mut lanes = Lanes::default();
        cell.raster_live(view, #[inline(always)] |i| accum.live(i), #[inline(always)] |i, s| {
            n += 1;
            if s.length > 0.0 {
                lanes.push(i, &s);
                if lanes.n == LANES {
                    // inlined here, so compiled for the caller's instruction set
                    lanes.flush_in(px, tiles, cont, piece, *threshold);
                }
            }
        });
        if lanes.n > 0 {
            lanes.flush_in(px, tiles, cont, piece, *threshold);
        }
        return n;
    }
    cell.raster_live(view, |i| accum.live(i), |i, s| {
        accum.apply(i, &s);
        n += 1;
    });
    n
}

const LANES: usize = 4;

/// Segments waiting to be integrated together ([`Continuous::thin_lanes`]).
#[derive(Default)]
struct Lanes {
    n: usize,
    px: [usize; LANES],
    v0: [f64; LANES],
    v1: [f64; LANES],
    len: [f64; LANES],
}

impl Lanes {
    #[inline(always)]
    fn push(&mut self, i: usize, s: &Segment) {
        let k = self.n;
        (self.px[k], self.v0[k], self.v1[k], self.len[k]) = (i, s.v0, s.v1, s.length);
        self.n += 1;
    }

    /// Integrate and composite what is waiting: the same per pixel as
    /// [`Accum::apply`] (a lane's result depends on its own segment only).
    /// Inlined into the cell loop, so compiled for its instruction set.
    #[inline(always)]
    fn flush_in(&mut self, px: &[AtomicU32], tiles: &Tiles, cont: &Continuous, piece: Option<usize>, threshold: f32) {
        for k in self.n..LANES {
            (self.v0[k], self.v1[k], self.len[k]) = (self.v0[0], self.v1[0], self.len[0]);
        }
        let (rgb, alpha, ok) = match piece {
            Some(p) => cont.thin_lanes_on::<LANES>(p, self.v0, self.v1, self.len),
            None => cont.thin_lanes::<LANES>(self.v0, self.v1, self.len),
        };
        for k in 0..self.n {
            let i = self.px[k];
            let a = ld(&px[4 * i + 3]);
            if a >= threshold {
                continue;
            }
            let (rgb, alpha) = if ok[k] {
                (rgb[k], alpha[k])
            } else if piece.is_some() {
                // not strictly inside the cell's piece: what thin_lanes would give
                cont.segment_inline(self.v0[k], self.v1[k], self.len[k])
            } else {
                cont.general(self.v0[k], self.v1[k], self.len[k])
            };
            composite(px, tiles, threshold, i, a, rgb, alpha);
        }
        self.n = 0;
    }
}

/// Pixel `i` (opacity `a`, below `threshold`) takes a segment's colour and
/// opacity behind what it holds; its tile learns when it becomes opaque.
#[inline(always)]
fn composite(px: &[AtomicU32], tiles: &Tiles, threshold: f32, i: usize, a: f32, rgb: [f64; 3], alpha: f64) {
    if !(alpha > 0.0) {
        return;
    }
    let w = 1.0 - a;
    for k in 0..3 {
        st(&px[4 * i + k], ld(&px[4 * i + k]) + w * rgb[k] as f32);
    }
    let na = a + w * alpha as f32;
    st(&px[4 * i + 3], na);
    if na >= threshold {
        tiles.retire(i);
    }
}

/// Draw the cells left when the graph stalled: condense the strongly
/// connected components of what remains, draw a component of several cells
/// by sorting its segments per pixel, and run the (now acyclic) rest.
fn draw_cycles(
    mesh: &TetMesh,
    view: &View,
    g: &Graph,
    accum: &Accum,
    start: Instant,
    control: &Control,
    stats: &mut MeshStats,
) -> Result<()> {
    let m = mesh.len();
    let left = |t: u32| g.keep[t as usize] && g.indegree[t as usize].load(Ordering::Relaxed) > 0;
    let nodes: Vec<u32> = (0..m as u32).into_par_iter().filter(|&t| left(t)).collect();
    let comps = graph::components(&nodes, left, |t, out| g.successors(mesh, t, |s| out.push(s)), m);
    let mut comp_of = vec![u32::MAX; m];
    for (c, members) in comps.iter().enumerate() {
        for &t in members {
            comp_of[t as usize] = c as u32;
        }
        if members.len() > 1 {
            stats.cycles += 1;
            stats.cycle_cells += members.len();
            stats.largest_cycle = stats.largest_cycle.max(members.len());
        }
    }
    // the condensation: edges between components, with multiplicity
    let mut start_of = vec![0u32; comps.len() + 1];
    let mut to: Vec<u32> = Vec::new();
    let mut indeg = vec![0u32; comps.len()];
    for (c, members) in comps.iter().enumerate() {
        for &t in members {
            g.successors(mesh, t, |s| {
                let d = comp_of[s as usize];
                if d != u32::MAX && d != c as u32 {
                    to.push(d);
                    indeg[d as usize] += 1;
                }
            });
        }
        start_of[c + 1] = to.len() as u32;
    }
    let sources: Vec<u32> = (0..comps.len() as u32).filter(|&c| indeg[c as usize] == 0).collect();
    let indeg: Vec<AtomicU32> = indeg.into_iter().map(AtomicU32::new).collect();
    let draw = |c: u32| -> u64 {
        let members = &comps[c as usize];
        let mut frags: Vec<(u32, u32, Segment)> = Vec::new();
        for &t in members {
            if mesh.has_nan(t as usize) {
                continue;
            }
            let cell = CellRaster::new(view, mesh, t as usize);
            // a pixel opaque before the component stays so: its fragments add nothing
            cell.raster_live(view, |i| accum.live(i), |i, s| frags.push((i as u32, t, s)));
        }
        // per pixel in depth order: exactly the order along the ray
        frags.sort_unstable_by(|a, b| {
            a.0.cmp(&b.0).then(a.2.t0.total_cmp(&b.2.t0)).then(a.2.t1.total_cmp(&b.2.t1)).then(a.1.cmp(&b.1))
        });
        for (i, _, s) in &frags {
            accum.apply(*i as usize, s);
        }
        frags.len() as u64
    };
    let round = Round { sources: &sources, indegree: &indeg, total: comps.len(), start, first_round: false, control };
    match parallel::run(&round, &mut stats.threads, draw, |c, f| {
        let (a, b) = (start_of[c as usize] as usize, start_of[c as usize + 1] as usize);
        for &d in &to[a..b] {
            f(d);
        }
    }) {
        Outcome::Finished => Ok(()),
        Outcome::Cancelled => Err(Error::Cancelled),
        Outcome::Stalled => unreachable!("the condensation of a graph is acyclic"),
    }
}

#[cfg(test)]
mod tests;

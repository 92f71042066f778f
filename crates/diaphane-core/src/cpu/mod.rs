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
//! sample it lands on is classified by its own position again.  Inside a
//! macrocell that is not transparent, the eight-lane batch may still reject
//! its samples before loading a voxel, when the visible-cell mask
//! (`grid::bricks::VisibleCells`) says none of their cells can reach an opaque
//! value; that, too, moves no sample and changes no value.
//!
//! Rays are grouped into tiles (16×16 by default) scheduled over rayon by work
//! stealing; each tile checks a cancel flag so a long render can be stopped.

mod accumulate;
#[cfg(target_arch = "x86_64")]
mod batch8;
pub mod channels;
pub mod clip;
pub mod labels;
mod lattice;
mod preint;
mod sampling;
#[cfg(target_arch = "x86_64")]
mod shade8;
#[cfg(target_arch = "x86_64")]
mod simd;
mod skipping;
mod tiles;
mod walk;

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};

use rayon::prelude::*;

pub use crate::backend::{Control, Prepared, RenderParams, RenderStats, WorkerProfile};
use crate::error::{invalid, Error, Result};
use crate::grid::bricks::{BrickedVolume, VisibleCells};
use crate::grid::macrocell::MacrocellGrid;
use crate::grid::volume::{Brick, Region, StridedView, Voxel};
use crate::image::{PartialImage, Rect};
use crate::scene::camera::RayFrame;
use lattice::{auto_tile, ray_bounds};
use tiles::{out_ptrs, TileJob};

/// Samples whose values are computed together before the method sees them.
const BATCH: usize = 8;

/// The most lattice points one ray may cross (the domain's diagonal over the
/// step): 10^7, a 16384³ volume at a step of 0.003 voxels.
pub const MAX_SAMPLES_PER_RAY: f64 = 1e7;

pub(crate) struct Ctx<'a, T> {
    data: StridedView<'a, T>,
    /// The owned region (∩ crop) in continuous voxel coordinates of the domain.
    region: Region,
    /// The clip planes in the same coordinates.
    planes: Vec<clip::VoxelPlane>,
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
    /// The bricked copy of the stored box the eight-lane batch samples, if any.
    bricked: Option<&'a BrickedVolume>,
    /// Which cells of the bricked copy can give a value with opacity under
    /// the render's table, if known.
    visible: Option<&'a VisibleCells>,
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
pub(crate) struct VoxelRay {
    u0: [f64; 3],
    du: [f64; 3],
    /// `1 / du` (infinite on axes the ray does not move along); only used to
    /// find macrocell exits, never to place a sample.
    inv_du: [f64; 3],
}

/// Where a sample falls: cell index in the stored box and fraction per axis.
#[derive(Clone, Copy)]
pub(crate) struct Loc {
    l: [usize; 3],
    f: [f32; 3],
}

/// Pointers into the output buffers; each tile writes only its own pixels.
#[derive(Clone, Copy)]
pub(crate) struct Out {
    color: *mut f32,
    value: *mut f32,
    count: *mut u32,
}
// SAFETY: tiles are disjoint, so no two threads write the same element.
unsafe impl Send for Out {}
unsafe impl Sync for Out {}

/// A ray being marched: its lattice, the next lattice index to look at, the
/// last one in the region, and what it has taken so far.
pub(crate) struct March<A> {
    r: VoxelRay,
    k: u64,
    k1: u64,
    samples: u64,
    acc: A,
}

/// Render one brick into `params.rect`.
pub fn render<T: Voxel>(
    brick: &Brick<'_, T>,
    prepared: &Prepared<'_>,
    params: &RenderParams,
    control: &Control,
) -> Result<(PartialImage, RenderStats)> {
    render_with(brick, prepared, params, control, None)
}

/// Render the channels of one brick (`channels.rs`); `brick` gives the lattice
/// and ownership and every channel is a brick of its stored box.
pub fn render_channels<T: Voxel>(
    brick: &Brick<'_, T>,
    prepared: &Prepared<'_>,
    params: &RenderParams,
    control: &Control,
    channels: &channels::Channels<'_>,
) -> Result<(PartialImage, RenderStats)> {
    channels.check(brick.data.shape())?;
    if !matches!(params.method, crate::scene::methods::Method::Composite) {
        return invalid(format!("several channels and labels render with composite, not {:?}", params.method));
    }
    render_with(brick, prepared, params, control, Some(channels))
}

fn render_with<T: Voxel>(
    brick: &Brick<'_, T>,
    prepared: &Prepared<'_>,
    params: &RenderParams,
    control: &Control,
    channels: Option<&channels::Channels<'_>>,
) -> Result<(PartialImage, RenderStats)> {
    let shade = params.shading.is_some() && params.method.info().uses_opacity;
    brick.check_ghosts(shade)?;
    if channels.is_some() && params.preintegrated {
        return invalid("preintegrated applies to one scalar volume, not to several channels or labels");
    }
    let preint = preint::check(brick, prepared, params, shade)?;
    if let Some(s) = &params.shading {
        s.validate()?;
    }
    if !(params.step > 0.0 && params.step.is_finite()) {
        return invalid(format!("step must be positive, got {}", params.step));
    }
    {
        // a ray crosses at most the domain's diagonal: refuse a lattice so fine
        // that one ray alone would take longer than a frame should (and a tile
        // longer than a cancel should wait)
        let g = &brick.grid;
        let diag = (0..3).map(|a| ((g.dims[a].max(1) - 1) as f64 * g.spacing[a]).powi(2)).sum::<f64>().sqrt();
        let per_ray = diag / (params.step * g.spacing.iter().cloned().fold(f64::INFINITY, f64::min));
        if per_ray > MAX_SAMPLES_PER_RAY {
            return invalid(format!(
                "step {} is too small for this volume: a ray through it would take {per_ray:.3e} samples (at most {MAX_SAMPLES_PER_RAY:e})",
                params.step
            ));
        }
    }
    let frame = params.ray_frame(brick.grid.origin)?;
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
    if matches!(prepared.bricked, Some(bv) if bv.shape != brick.data.shape()) {
        return Err(Error::Shape("bricked copy does not belong to this brick".into()));
    }
    if let Some(vc) = prepared.visible {
        if !matches!(prepared.bricked, Some(bv) if bv.bricks == vc.bricks) {
            return Err(Error::Shape("visible-cell mask does not belong to this brick's bricked copy".into()));
        }
        if prepared.table.opaque_ranges() != Some(&vc.ranges) {
            return Err(Error::Shape("visible-cell mask was built for another transfer function".into()));
        }
    }

    let g = &brick.grid;
    let mut region = Region::owned_voxels(g, &brick.owned);
    if let Some((lo, hi)) = params.crop {
        let to_voxel = |p: [f64; 3]| [0, 1, 2].map(|a| (p[a] - g.origin[a]) / g.spacing[a]);
        region = region.crop(to_voxel(lo), to_voxel(hi));
    }
    let planes = clip::voxel_planes(params, g)?;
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
        planes,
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
        bricked: prepared.bricked,
        visible: prepared.visible,
        #[cfg(target_arch = "x86_64")]
        batch8: None,
    };
    #[cfg(target_arch = "x86_64")]
    if T::IS_F32 || ctx.bricked.is_some() {
        ctx.batch8 = simd::Batch8::new(dt, ctx.cell_hi, ctx.stored_lo, s, ctx.strides, ctx.dims, ctx.bricked, T::IS_F32);
    }
    let out = out_ptrs(&mut image);
    let threshold = params.early_termination.unwrap_or(f32::INFINITY);
    let shading = params.shading.unwrap_or_default();

    let cull = ray_bounds(&ctx.frame, &region, g, r);
    let job = TileJob { ctx: &ctx, params, table: prepared.table, out, rect: r, cull, col_major, shade, threshold, shading, preint, channels };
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::Vec3;
    use crate::scene::camera::{Camera, Projection};
    use crate::grid::volume::Grid;
    use crate::image::Rect;
    use lattice::ray_bounds;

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


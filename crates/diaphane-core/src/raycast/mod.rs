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

pub use methods::{Blend, Method, MethodInfo, METHODS};
pub use shading::Shading;

use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};

use rayon::prelude::*;

use crate::camera::{Camera, RayFrame};
use crate::error::{invalid, Error, Result};
use crate::geom::Vec3;
use crate::image::{PartialData, PartialImage, Rect};
use crate::macrocell::{MacrocellGrid, CELL_SHIFT};
use crate::transfer::Table;
use crate::volume::{Brick, Region, StridedView, Voxel};
use methods::{Accumulate, Average, Cell, Composite, Maximum, Minimum};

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
    /// Task shape in pixels (width, height): tiles by default; `[width, 1]`
    /// gives scanlines and `[1, 1]` single pixels, for measuring their cost.
    pub tile: [u32; 2],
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
            tile: [16, 16],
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

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RenderStats {
    /// Samples interpolated (including transparent ones, excluding skipped space).
    pub samples: u64,
    /// Rays that intersected the owned region.
    pub rays: u64,
    pub tiles: u64,
}

/// Per-brick state that does not depend on the camera: the macrocell grid and
/// the transfer function classification it was last given.
pub struct Prepared<'a> {
    pub cells: &'a MacrocellGrid,
    pub table: &'a Table,
    /// `transparent` flags per macrocell for `table` (see [`MacrocellGrid::classify`]).
    pub transparent: &'a [u8],
}

struct Ctx<'a, T> {
    data: StridedView<'a, T>,
    region: Region,
    frame: RayFrame,
    dt: f64,
    eps: f64,
    origin: [f64; 3],
    spacing: [f64; 3],
    inv_spacing: [f64; 3],
    dims: [i64; 3],
    stored_lo: [i64; 3],
    /// Global index of the last stored cell per axis.
    cell_hi: [i64; 3],
    /// Last stored plane per axis (global).
    plane_hi: [usize; 3],
    mdims: [usize; 3],
    cells: &'a MacrocellGrid,
    transparent: &'a [u8],
    strides: [isize; 3],
    grad_scale: [f32; 3],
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
    /// Global cell index (clamped to the stored cells) and fraction along `a`.
    #[inline(always)]
    fn locate(&self, a: usize, p: f64) -> (i64, f32) {
        let u = (p - self.origin[a]) * self.inv_spacing[a];
        let ig = (u.floor() as i64).clamp(self.stored_lo[a], self.cell_hi[a]);
        (ig, (u - ig as f64).clamp(0.0, 1.0) as f32)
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

    /// Range of lattice indices whose sample lies in the region, or None.
    #[inline(always)]
    fn k_range(&self, s: Vec3, d: Vec3) -> Option<(u64, u64)> {
        let r = &self.region;
        let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
        for a in 0..3 {
            let (sa, da) = (s.get(a), d.get(a));
            if da == 0.0 {
                // no slab on this axis: the start coordinate decides
                if !r.contains_axis(a, sa) {
                    return None;
                }
            } else {
                let inv = 1.0 / da;
                let ta = (r.lo[a] - sa) * inv;
                let tb = (r.hi[a] - sa) * inv;
                t0 = t0.max(ta.min(tb));
                t1 = t1.min(ta.max(tb));
            }
        }
        if !(t0 <= t1 + self.dt) {
            return None;
        }
        let mut k0 = ((t0 / self.dt).floor() - 1.0).max(0.0) as u64;
        let mut k1 = ((t1 / self.dt).ceil() + 1.0).max(0.0) as u64;
        while k0 <= k1 && !r.contains(self.point(s, d, k0)) {
            k0 += 1;
        }
        while k1 > k0 && !r.contains(self.point(s, d, k1)) {
            k1 -= 1;
        }
        (k0 <= k1 && r.contains(self.point(s, d, k0))).then_some((k0, k1))
    }

    /// The lattice point `p = start + (k * dt) * dir`, the same operations everywhere.
    #[inline(always)]
    fn point(&self, s: Vec3, d: Vec3, k: u64) -> Vec3 {
        let t = k as f64 * self.dt;
        Vec3::new(s.x + t * d.x, s.y + t * d.y, s.z + t * d.z)
    }

    #[inline(always)]
    fn walk<A: Accumulate, const SHADE: bool, const SKIP: bool>(&self, s: Vec3, d: Vec3, acc: &mut A) -> (u64, bool) {
        let Some((k0, k1)) = self.k_range(s, d) else {
            return (0, false);
        };
        let inv_d = [1.0 / d.x, 1.0 / d.y, 1.0 / d.z];
        let dv = [d.x, d.y, d.z];
        let sv = [s.x, s.y, s.z];
        let mut samples = 0u64;
        let mut k = k0;
        while k <= k1 {
            let p = self.point(s, d, k);
            let (gx, fx) = self.locate(0, p.x);
            let (gy, fy) = self.locate(1, p.y);
            let (gz, fz) = self.locate(2, p.z);
            let (lx, ly, lz) = (
                (gx - self.stored_lo[0]) as usize,
                (gy - self.stored_lo[1]) as usize,
                (gz - self.stored_lo[2]) as usize,
            );
            let (mx, my, mz) = (lx >> CELL_SHIFT, ly >> CELL_SHIFT, lz >> CELL_SHIFT);
            let mi = mx + self.mdims[0] * (my + self.mdims[1] * mz);
            // SAFETY: local cells lie in the stored box, so mi < number of macrocells.
            let mm = unsafe { *self.cells.minmax.get_unchecked(mi) };
            let cell = Cell { min: mm[0], max: mm[1], transparent: unsafe { *self.transparent.get_unchecked(mi) } != 0 };
            if SKIP && acc.skip(cell) {
                let m = [mx, my, mz];
                let mut t_exit = f64::INFINITY;
                for a in 0..3 {
                    if dv[a] == 0.0 {
                        continue;
                    }
                    let lo_plane = self.stored_lo[a] as usize + (m[a] << CELL_SHIFT);
                    let plane = if dv[a] > 0.0 {
                        (lo_plane + (1 << CELL_SHIFT)).min(self.plane_hi[a])
                    } else {
                        lo_plane
                    };
                    let x = self.origin[a] + plane as f64 * self.spacing[a];
                    t_exit = t_exit.min((x - sv[a]) * inv_d[a]);
                }
                let kn = ((t_exit - self.eps) / self.dt).ceil();
                k = if kn > k as f64 { kn as u64 } else { k + 1 };
                continue;
            }
            let off = self.data.offset(lx, ly, lz);
            let f = [fx, fy, fz];
            let v = self.value_at(off, f);
            k += 1;
            if v.is_nan() {
                continue;
            }
            samples += 1;
            let done = if SHADE {
                acc.sample(v, || self.gradient([gx, gy, gz], off, f))
            } else {
                acc.sample(v, || [0.0; 3])
            };
            if done {
                break;
            }
        }
        (samples, true)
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
    if params.tile[0] == 0 || params.tile[1] == 0 {
        return invalid("tile size must be positive");
    }
    if let Some(et) = params.early_termination {
        if !(et > 0.0 && et <= 1.0) {
            return invalid(format!("early termination threshold must be in (0, 1], got {et}"));
        }
    }
    let cells_expected = {
        let s = brick.data.shape();
        [(s[0] - 1).div_ceil(1 << CELL_SHIFT), (s[1] - 1).div_ceil(1 << CELL_SHIFT), (s[2] - 1).div_ceil(1 << CELL_SHIFT)]
    };
    if prepared.cells.dims != cells_expected || prepared.transparent.len() != prepared.cells.len() {
        return Err(Error::Shape("macrocell grid does not belong to this brick".into()));
    }

    let g = &brick.grid;
    let mut region = Region::owned(g, &brick.owned);
    if let Some((lo, hi)) = params.crop {
        region = region.crop(lo, hi);
    }
    let dt = params.step * g.min_spacing();
    let kind = params.method.info().partial;
    let mut image = PartialImage::new(params.width, params.height, r, kind);
    let stats_samples = AtomicU64::new(0);
    let stats_rays = AtomicU64::new(0);
    let (tw, th) = (params.tile[0], params.tile[1]);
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
        return Ok((image, RenderStats { samples: 0, rays: 0, tiles: tiles.len() as u64 }));
    }

    let s = brick.data.shape();
    let ctx = Ctx {
        data: brick.data,
        region,
        frame,
        dt,
        eps: 1e-7 * g.min_spacing(),
        origin: g.origin,
        spacing: g.spacing,
        inv_spacing: [1.0 / g.spacing[0], 1.0 / g.spacing[1], 1.0 / g.spacing[2]],
        dims: [g.dims[0] as i64, g.dims[1] as i64, g.dims[2] as i64],
        stored_lo: [brick.stored.lo[0] as i64, brick.stored.lo[1] as i64, brick.stored.lo[2] as i64],
        cell_hi: [
            (brick.stored.lo[0] + s[0] - 2) as i64,
            (brick.stored.lo[1] + s[1] - 2) as i64,
            (brick.stored.lo[2] + s[2] - 2) as i64,
        ],
        plane_hi: [brick.stored.lo[0] + s[0] - 1, brick.stored.lo[1] + s[1] - 1, brick.stored.lo[2] + s[2] - 1],
        mdims: prepared.cells.dims,
        cells: prepared.cells,
        transparent: prepared.transparent,
        strides: brick.data.strides(),
        grad_scale: [
            (0.5 / g.spacing[0]) as f32,
            (0.5 / g.spacing[1]) as f32,
            (0.5 / g.spacing[2]) as f32,
        ],
    };
    let out = image.out_ptrs();
    let threshold = params.early_termination.unwrap_or(f32::INFINITY);
    let shading = params.shading.unwrap_or_default();
    let rw = r.width() as usize;

    tiles.par_iter().with_max_len(1).for_each(|tile| {
        if control.cancel.load(Ordering::Relaxed) {
            return;
        }
        let (mut samples, mut rays) = (0u64, 0u64);
        for py in tile.y0..tile.y1 {
            for px in tile.x0..tile.x1 {
                let idx = (py - r.y0) as usize * rw + (px - r.x0) as usize;
                let (st, d) = ctx.frame.ray(px, py);
                let (n, hit) = match params.method {
                    Method::Composite => {
                        let light = [-d.x as f32, -d.y as f32, -d.z as f32];
                        let mut acc = Composite {
                            table: prepared.table,
                            shading: shade.then_some((shading, light)),
                            threshold,
                            rgb: [0.0; 3],
                            alpha: 0.0,
                        };
                        let res = match (shade, params.skipping) {
                            (true, true) => ctx.walk::<_, true, true>(st, d, &mut acc),
                            (true, false) => ctx.walk::<_, true, false>(st, d, &mut acc),
                            (false, true) => ctx.walk::<_, false, true>(st, d, &mut acc),
                            (false, false) => ctx.walk::<_, false, false>(st, d, &mut acc),
                        };
                        // SAFETY: idx is inside this tile's pixels of the rect.
                        unsafe {
                            let c = out.color.add(idx * 4);
                            *c = acc.rgb[0];
                            *c.add(1) = acc.rgb[1];
                            *c.add(2) = acc.rgb[2];
                            *c.add(3) = acc.alpha;
                        }
                        res
                    }
                    Method::Maximum => {
                        let mut acc = Maximum { value: f32::NEG_INFINITY, count: 0 };
                        let res = if params.skipping {
                            ctx.walk::<_, false, true>(st, d, &mut acc)
                        } else {
                            ctx.walk::<_, false, false>(st, d, &mut acc)
                        };
                        unsafe { store_scalar(out, idx, acc.value, acc.count) };
                        res
                    }
                    Method::Minimum => {
                        let mut acc = Minimum { value: f32::INFINITY, count: 0 };
                        let res = if params.skipping {
                            ctx.walk::<_, false, true>(st, d, &mut acc)
                        } else {
                            ctx.walk::<_, false, false>(st, d, &mut acc)
                        };
                        unsafe { store_scalar(out, idx, acc.value, acc.count) };
                        res
                    }
                    Method::Average => {
                        let mut acc = Average { sum: 0.0, count: 0 };
                        let res = if params.skipping {
                            ctx.walk::<_, false, true>(st, d, &mut acc)
                        } else {
                            ctx.walk::<_, false, false>(st, d, &mut acc)
                        };
                        unsafe { store_scalar(out, idx, acc.sum as f32, acc.count) };
                        res
                    }
                };
                samples += n;
                rays += hit as u64;
            }
        }
        stats_samples.fetch_add(samples, Ordering::Relaxed);
        stats_rays.fetch_add(rays, Ordering::Relaxed);
        control.tiles_done.fetch_add(1, Ordering::Relaxed);
    });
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
        },
    ))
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

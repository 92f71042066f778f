//! The global sampling lattice (DESIGN §2): the range of lattice indices a ray
//! has in the owned region (slab test widened by a step, ends trimmed by
//! position, then by the clip planes), the start of a march, and which pixels
//! can see the region.

use crate::geom::Vec3;
use crate::grid::volume::{Grid, Region, Voxel};
use crate::image::Rect;
use crate::scene::camera::RayFrame;

use super::clip::clip_range;
use super::{Ctx, March, VoxelRay};

impl<T: Voxel> Ctx<'_, T> {
    /// Range of lattice indices whose point lies in the region, or None.
    #[inline(always)]
    pub(super) fn k_range(&self, r: &VoxelRay) -> Option<(u64, u64)> {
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

    /// The lattice range of `r` in the region, trimmed by the clip planes
    /// (every walk starts from here: the scalar and the channels' march).
    #[inline(always)]
    pub(super) fn kept_range(&self, r: &VoxelRay) -> Option<(u64, u64)> {
        let range = self.k_range(r);
        if self.planes.is_empty() {
            return range;
        }
        range.and_then(|ks| clip_range(&self.planes, r, self.dt, ks, |k| self.point(r, k)))
    }

    /// Start marching a ray: its lattice range in the region, or the
    /// accumulator back untouched when no lattice point lies in it.
    #[inline(always)]
    pub(super) fn start<A>(&self, s: Vec3, d: Vec3, acc: A) -> std::result::Result<March<A>, A> {
        let r = self.voxel_ray(s, d);
        match self.kept_range(&r) {
            Some((k0, k1)) => Ok(March { r, k: k0, k1, samples: 0, acc }),
            None => Err(acc),
        }
    }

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
pub(super) fn auto_tile(frame: &RayFrame, spacing: &[f64; 3], strides: &[isize; 3], rect: Rect) -> ([u32; 2], bool) {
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
pub(super) fn ray_bounds(frame: &RayFrame, region: &Region, grid: &Grid, rect: Rect) -> Rect {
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
pub(super) fn floor_steps(x: f64) -> u64 {
    if x > 0.0 {
        (x as i64) as u64
    } else {
        0
    }
}


//! Clip planes (DESIGN §6): a sample is kept when its point lies on the
//! non-negative side of every plane.
//!
//! A plane `(q, n)` given in world space becomes, in the continuous voxel
//! coordinates `u` the ray caster places its points in (`x = origin + u *
//! spacing`), the affine function `f(u) = m · u + c` with `m = n * spacing` and
//! `c = n · (origin - q)`; a point is kept when `f(u) >= 0`.  Along a ray `f` is
//! linear in the lattice index `k`, so the kept indices of one plane are a
//! half-line `[k*, ∞)` or `[0, k*]`, and of all planes an interval: clipping
//! trims the ray's lattice range at both ends, the kept samples stay
//! contiguous and the walk is unchanged.
//!
//! Exact in parallel: the boundary `k*` of each plane is found from the ray and
//! the plane alone (an estimate from the slope, then corrected by testing the
//! sample points themselves), never from the brick's range, so every brick of a
//! split volume trims a ray at the same index as the whole volume does and the
//! bricks still share out exactly the samples the whole volume keeps.

use crate::backend::RenderParams;
use crate::error::{invalid, Result};
use crate::grid::volume::Grid;

use super::VoxelRay;

/// The most clip planes a frame may have.
pub const MAX_CLIP_PLANES: usize = 6;

/// Beyond this many steps a boundary is "never": no real ray is that long, and
/// lattice points stay exact integers times `dt` well below it.
const FAR: f64 = (1u64 << 50) as f64;

/// How many sample points the estimate of a boundary is corrected by at most
/// (the estimate is off by far less than one step for any ray shorter than `FAR`).
const CORRECT: usize = 4;

/// A clip plane in voxel coordinates: `u` is kept when `m · u + c >= 0`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoxelPlane {
    m: [f64; 3],
    c: f64,
}

impl VoxelPlane {
    /// The plane through world point `q` with world normal `n` (not normalised
    /// by the caller: any positive multiple keeps the same side), on `grid`.
    pub(crate) fn of(q: [f64; 3], n: [f64; 3], grid: &Grid) -> Self {
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        let n = n.map(|v| v / len);
        let m = [0, 1, 2].map(|a| n[a] * grid.spacing[a]);
        let c = (0..3).map(|a| n[a] * (grid.origin[a] - q[a])).sum();
        VoxelPlane { m, c }
    }

    /// `(m, c)`: the plane keeps `u` when `m · u + c >= 0` (for the GPU's
    /// uniforms, which evaluate the same function in float32).
    pub fn coefficients(&self) -> ([f64; 3], f64) {
        (self.m, self.c)
    }

    #[inline(always)]
    fn value(&self, u: [f64; 3]) -> f64 {
        self.m[0] * u[0] + self.m[1] * u[1] + self.m[2] * u[2] + self.c
    }

    #[inline(always)]
    pub(crate) fn keeps(&self, u: [f64; 3]) -> bool {
        self.value(u) >= 0.0
    }
}

/// The planes of `params` in voxel coordinates of `grid`, checked: at most
/// [`MAX_CLIP_PLANES`], finite points, finite non-zero normals.
pub fn voxel_planes(params: &RenderParams, grid: &Grid) -> Result<Vec<VoxelPlane>> {
    let planes = &params.clip_planes;
    check_planes(planes, MAX_CLIP_PLANES, "")?;
    Ok(planes.iter().map(|(q, n)| VoxelPlane::of(*q, *n, grid)).collect())
}

/// World-space `(point, normal)` planes checked: at most `max` (`what` says
/// what the count includes), finite points, finite non-zero normals.  The ray
/// caster's and the cell projector's planes go through it.
pub fn check_planes(planes: &[([f64; 3], [f64; 3])], max: usize, what: &str) -> Result<()> {
    if planes.len() > max {
        return invalid(format!("at most {max} clip planes{what}, got {}", planes.len()));
    }
    for (i, (q, n)) in planes.iter().enumerate() {
        if !q.iter().chain(n.iter()).all(|v| v.is_finite()) {
            return invalid(format!("clip plane {i}: point {q:?} and normal {n:?} must be finite"));
        }
        if n.iter().all(|&v| v == 0.0) {
            return invalid(format!("clip plane {i}: the normal is zero"));
        }
    }
    Ok(())
}

/// The part of the lattice range `[k0, k1]` of ray `r` that every plane keeps
/// (None when nothing is left).  `point(k)` is the ray's lattice point `k` in
/// voxel coordinates, computed as the renderer computes it.
#[inline]
pub(super) fn clip_range(
    planes: &[VoxelPlane],
    r: &VoxelRay,
    dt: f64,
    (mut k0, mut k1): (u64, u64),
    point: impl Fn(u64) -> [f64; 3],
) -> Option<(u64, u64)> {
    for p in planes {
        let slope = dt * (p.m[0] * r.du[0] + p.m[1] * r.du[1] + p.m[2] * r.du[2]);
        if slope > 0.0 {
            k0 = k0.max(first_kept(p, -p.value(r.u0) / slope, &point));
        } else if slope < 0.0 {
            k1 = k1.min(last_kept(p, -p.value(r.u0) / slope, &point)?);
        } else if !p.keeps(r.u0) {
            // parallel to the plane: the start decides for the whole ray
            return None;
        }
        if k0 > k1 {
            return None;
        }
    }
    Some((k0, k1))
}

/// A plane the ray enters (kept from `k*` on): the first kept index, searched
/// from the estimated crossing `est`.
fn first_kept(p: &VoxelPlane, est: f64, point: &impl Fn(u64) -> [f64; 3]) -> u64 {
    if est >= FAR {
        return FAR as u64;
    }
    let mut k = if est > 0.0 { est.ceil() as u64 } else { 0 };
    for _ in 0..CORRECT {
        if k > 0 && p.keeps(point(k - 1)) {
            k -= 1;
        } else {
            break;
        }
    }
    for _ in 0..CORRECT {
        if p.keeps(point(k)) {
            break;
        }
        k += 1;
    }
    k
}

/// A plane the ray leaves (kept up to `k*`): the last kept index, or None when
/// even the start is cut away.
fn last_kept(p: &VoxelPlane, est: f64, point: &impl Fn(u64) -> [f64; 3]) -> Option<u64> {
    if est >= FAR {
        return Some(FAR as u64);
    }
    let mut k = if est > 0.0 { est.floor() as u64 } else { 0 };
    for _ in 0..CORRECT {
        if p.keeps(point(k + 1)) {
            k += 1;
        } else {
            break;
        }
    }
    for _ in 0..CORRECT {
        if p.keeps(point(k)) {
            return Some(k);
        }
        if k == 0 {
            return None;
        }
        k -= 1;
    }
    Some(k)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small deterministic generator (the tests need no crate for it).
    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f64 {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
        fn range(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * self.next()
        }
    }

    fn ray(g: &mut Lcg, axis_aligned: bool) -> VoxelRay {
        let u0 = [g.range(-20.0, 60.0), g.range(-20.0, 60.0), g.range(-20.0, 60.0)];
        let mut du = [g.range(-1.0, 1.0), g.range(-1.0, 1.0), g.range(-1.0, 1.0)];
        if axis_aligned {
            du = [0.0, 0.0, 0.0];
            du[(g.next() * 3.0) as usize % 3] = if g.next() < 0.5 { 1.0 } else { -1.0 };
        }
        VoxelRay { u0, du, inv_du: du.map(|d| 1.0 / d) }
    }

    /// The ray caster's lattice point (the same operations as `Ctx::point`).
    fn point(r: &VoxelRay, dt: f64, k: u64) -> [f64; 3] {
        let t = (k as i64) as f64 * dt;
        [r.u0[0] + t * r.du[0], r.u0[1] + t * r.du[1], r.u0[2] + t * r.du[2]]
    }

    #[test]
    fn the_trimmed_range_is_exactly_the_kept_samples_and_the_same_for_every_brick() {
        let grid = Grid { dims: [40, 40, 40], spacing: [0.7, 1.0, 1.3], origin: [-3.0, 2.0, 0.5] };
        let mut g = Lcg(7);
        let mut cut_some = false;
        for case in 0..400 {
            let n_planes = 1 + case % 3;
            let planes: Vec<VoxelPlane> = (0..n_planes)
                .map(|_| {
                    let q = [g.range(-3.0, 25.0), g.range(2.0, 40.0), g.range(0.5, 50.0)];
                    let mut n = [g.range(-1.0, 1.0), g.range(-1.0, 1.0), g.range(-1.0, 1.0)];
                    if case % 5 == 0 {
                        n = [0.0, 0.0, 0.0];
                        n[case % 3] = 1.0; // an axis plane, as the crop box's faces
                    }
                    VoxelPlane::of(q, n, &grid)
                })
                .collect();
            let r = ray(&mut g, case % 7 == 0);
            let dt = 0.5 * 0.7;
            let pt = |k| point(&r, dt, k);
            let whole = (0u64, 400u64);
            let kept: Vec<u64> = (whole.0..=whole.1).filter(|&k| planes.iter().all(|p| p.keeps(pt(k)))).collect();
            let got = clip_range(&planes, &r, dt, whole, pt);
            match got {
                None => assert!(kept.is_empty(), "case {case}: all cut, but {kept:?} are kept"),
                Some((a, b)) => {
                    assert_eq!((a, b), (kept[0], *kept.last().unwrap()), "case {case}");
                    assert_eq!(kept.len() as u64, b - a + 1, "case {case}: kept samples not contiguous");
                    cut_some |= a > whole.0 || b < whole.1;
                }
            }
            // a brick's part of the range is trimmed to the same samples
            for (lo, hi) in [(0u64, 37u64), (38, 150), (151, 400)] {
                let part = clip_range(&planes, &r, dt, (lo, hi), pt);
                let expect = got.and_then(|(a, b)| (a.max(lo) <= b.min(hi)).then_some((a.max(lo), b.min(hi))));
                assert_eq!(part, expect, "case {case}, brick ({lo}, {hi})");
            }
        }
        assert!(cut_some, "the random planes were meant to cut some rays");
    }

    #[test]
    fn bad_planes_are_named() {
        let grid = Grid { dims: [4, 4, 4], spacing: [1.0; 3], origin: [0.0; 3] };
        let cam = crate::scene::camera::Camera {
            position: crate::geom::Vec3::new(0.0, -10.0, 0.0),
            focal_point: crate::geom::Vec3::default(),
            view_up: crate::geom::Vec3::new(0.0, 0.0, 1.0),
            projection: crate::scene::camera::Projection::Perspective { fov_deg: 30.0 },
        };
        let mut params = RenderParams::new(cam, 8, 8);
        params.clip_planes = vec![([0.0; 3], [0.0; 3])];
        assert!(voxel_planes(&params, &grid).unwrap_err().to_string().contains("normal is zero"));
        params.clip_planes = vec![([f64::NAN, 0.0, 0.0], [1.0, 0.0, 0.0])];
        assert!(voxel_planes(&params, &grid).unwrap_err().to_string().contains("finite"));
        params.clip_planes = vec![([0.0; 3], [1.0, 0.0, 0.0]); 7];
        assert!(voxel_planes(&params, &grid).unwrap_err().to_string().contains("at most 6"));
    }
}

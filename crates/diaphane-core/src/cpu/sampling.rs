//! Sampling: where a lattice point falls in the stored box (cell index clamped
//! to the last cell, fractions to [0, 1]), its trilinear value, and the
//! central-difference gradient (one-sided only at the faces of the domain).

use crate::geom::Vec3;
use crate::grid::volume::{StridedView, Voxel};

use super::{Ctx, Loc, VoxelRay};

impl<T: Voxel> Ctx<'_, T> {
    pub(super) fn voxel_ray(&self, s: Vec3, d: Vec3) -> VoxelRay {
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
    pub(super) fn point(&self, r: &VoxelRay, k: u64) -> [f64; 3] {
        let t = (k as i64) as f64 * self.dt; // via i64: one instruction, k < 2^63
        [r.u0[0] + t * r.du[0], r.u0[1] + t * r.du[1], r.u0[2] + t * r.du[2]]
    }

    /// Cell index (clamped to the stored cells) and fraction of a point.
    #[inline(always)]
    pub(super) fn locate(&self, u: [f64; 3]) -> Loc {
        let l = self.cell_of(u);
        Loc { l, f: self.fraction(u, l) }
    }

    /// Stored-box cell of a point.  Only points that passed the region test (on
    /// these same u values) are located, so stored_lo <= region.lo <= u <= last
    /// stored plane: truncation is floor, and only a point exactly on the last
    /// stored plane (the domain's closed far face) needs its cell clamped.
    #[inline(always)]
    pub(super) fn cell_of(&self, u: [f64; 3]) -> [usize; 3] {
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
    pub(super) fn fraction(&self, u: [f64; 3], l: [usize; 3]) -> [f32; 3] {
        [0, 1, 2].map(|a| (u[a] - (l[a] as i64 + self.stored_lo[a]) as f64) as f32)
    }

    #[inline(always)]
    pub(super) fn local_offset(&self, l: [usize; 3]) -> isize {
        l[0] as isize * self.strides[0] + l[1] as isize * self.strides[1] + l[2] as isize * self.strides[2]
    }

    #[inline(always)]
    pub(super) fn global(&self, l: [usize; 3]) -> [i64; 3] {
        [l[0] as i64 + self.stored_lo[0], l[1] as i64 + self.stored_lo[1], l[2] as i64 + self.stored_lo[2]]
    }

    #[inline(always)]
    pub(super) fn value_at(&self, off: isize, f: [f32; 3]) -> f32 {
        // SAFETY: `off` addresses a stored cell, whose 8 corners are stored.
        unsafe { value_in(&self.data, self.strides, off, f) }
    }

    /// The trilinear value of a sample (cell `l`, fraction `f`) and the
    /// field's derivative along `du` (voxel units per unit of ray parameter),
    /// from one load of the cell's eight corners; the value is
    /// [`Self::value_at`]'s, bit for bit.
    #[inline(always)]
    pub(super) fn value_slope(&self, l: [usize; 3], f: [f32; 3], du: [f64; 3]) -> (f32, f32) {
        // SAFETY: a located cell is stored, with its 8 corners.
        let c = unsafe { corners_in(&self.data, self.strides, self.local_offset(l)) };
        value_slope_of(c, f, du)
    }

    /// Central-difference gradient at a sample (cell at global index `g`, local
    /// offset `off`, fraction `f`); one-sided only at the faces of the whole domain.
    pub(super) fn gradient(&self, g: [i64; 3], off: isize, f: [f32; 3]) -> [f32; 3] {
        // SAFETY: the ghost check guarantees the neighbours inside the domain are stored.
        unsafe { gradient_in(&self.data, self.strides, self.dims, self.grad_scale, g, off, f) }
    }

}

/// Central-difference gradient of `data` (strides `s`) at a stored voxel
/// (global index `g` in a domain of `dims`, element offset `off`), scaled by
/// `scale` = 1 / (2 spacing); one-sided only at the faces of the whole domain.
///
/// # Safety
/// The voxel's neighbours inside the domain must be stored (the ghost layers).
#[inline(always)]
pub(super) unsafe fn voxel_gradient_in<T: Voxel>(
    data: &StridedView<'_, T>,
    strides: [isize; 3],
    dims: [i64; 3],
    scale: [f32; 3],
    g: [i64; 3],
    off: isize,
) -> [f32; 3] {
    let mut out = [0.0f32; 3];
    for a in 0..3 {
        let s = strides[a];
        out[a] = if g[a] == 0 {
            (data.at_offset(off + s) - data.at_offset(off)) * 2.0
        } else if g[a] == dims[a] - 1 {
            (data.at_offset(off) - data.at_offset(off - s)) * 2.0
        } else {
            data.at_offset(off + s) - data.at_offset(off - s)
        } * scale[a];
    }
    out
}

/// The gradient at a sample: the voxel gradients of its cell's 8 corners,
/// interpolated trilinearly.
///
/// # Safety
/// As [`voxel_gradient_in`], for the 8 corners of the cell at `off`.
#[inline(always)]
pub(super) unsafe fn gradient_in<T: Voxel>(
    data: &StridedView<'_, T>,
    strides: [isize; 3],
    dims: [i64; 3],
    scale: [f32; 3],
    g: [i64; 3],
    off: isize,
    f: [f32; 3],
) -> [f32; 3] {
    let [sx, sy, sz] = strides;
    let mut corners = [[0.0f32; 3]; 8];
    for (n, c) in corners.iter_mut().enumerate() {
        let (dx, dy, dz) = ((n & 1) as i64, ((n >> 1) & 1) as i64, ((n >> 2) & 1) as i64);
        let o = off + dx as isize * sx + dy as isize * sy + dz as isize * sz;
        *c = voxel_gradient_in(data, strides, dims, scale, [g[0] + dx, g[1] + dy, g[2] + dz], o);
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

/// Trilinear value of the cell at element offset `off` of `data` (strides `s`).
///
/// # Safety
/// The cell's 8 corners must be stored in `data`.
#[inline(always)]
pub(super) unsafe fn value_in<T: Voxel>(data: &StridedView<'_, T>, s: [isize; 3], off: isize, f: [f32; 3]) -> f32 {
    trilinear(corners_in(data, s, off), f)
}

/// The 8 corners of the cell at element offset `off`, x fastest.
///
/// # Safety
/// As [`value_in`].
#[inline(always)]
unsafe fn corners_in<T: Voxel>(data: &StridedView<'_, T>, s: [isize; 3], off: isize) -> [f32; 8] {
    let [sx, sy, sz] = s;
    [
        data.at_offset(off),
        data.at_offset(off + sx),
        data.at_offset(off + sy),
        data.at_offset(off + sx + sy),
        data.at_offset(off + sz),
        data.at_offset(off + sx + sz),
        data.at_offset(off + sy + sz),
        data.at_offset(off + sx + sy + sz),
    ]
}

#[inline(always)]
pub(super) fn lerp(a: f32, b: f32, f: f32) -> f32 {
    // exact at both ends: f = 0 gives a, f = 1 gives b
    a * (1.0 - f) + b * f
}

/// The trilinear value of a cell's corners `c` at fraction `f` and the
/// field's derivative along `du` ([`Ctx::value_slope`]).
#[inline(always)]
pub(super) fn value_slope_of(c: [f32; 8], f: [f32; 3], du: [f64; 3]) -> (f32, f32) {
    let gx = lerp(lerp(c[1] - c[0], c[3] - c[2], f[1]), lerp(c[5] - c[4], c[7] - c[6], f[1]), f[2]);
    let gy = lerp(lerp(c[2] - c[0], c[3] - c[1], f[0]), lerp(c[6] - c[4], c[7] - c[5], f[0]), f[2]);
    let x0 = lerp(lerp(c[0], c[1], f[0]), lerp(c[2], c[3], f[0]), f[1]);
    let x1 = lerp(lerp(c[4], c[5], f[0]), lerp(c[6], c[7], f[0]), f[1]);
    let slope = gx * du[0] as f32 + gy * du[1] as f32 + (x1 - x0) * du[2] as f32;
    (trilinear(c, f), slope)
}

#[inline(always)]
pub(super) fn trilinear(c: [f32; 8], f: [f32; 3]) -> f32 {
    let x00 = lerp(c[0], c[1], f[0]);
    let x10 = lerp(c[2], c[3], f[0]);
    let x01 = lerp(c[4], c[5], f[0]);
    let x11 = lerp(c[6], c[7], f[0]);
    lerp(lerp(x00, x10, f[1]), lerp(x01, x11, f[1]), f[2])
}


//! Empty-space skipping: the exit of a macrocell (or of a coarser pyramid
//! cell), the first lattice point at or beyond it, and runs of transparent
//! single cells followed by a 3D-DDA.  A jump never moves a sample.

use crate::grid::volume::Voxel;

use super::accumulate::Cell;
use super::lattice::floor_steps;
use super::{Ctx, VoxelRay};

impl<T: Voxel> Ctx<'_, T> {
    /// Ray parameter where the ray leaves the pyramid cell of `level` holding
    /// macrocell `m` (per-axis indices; level 0 is the macrocell itself).
    #[inline(always)]
    pub(super) fn cell_exit(&self, r: &VoxelRay, m: [usize; 3], level: u32) -> f64 {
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
    pub(super) fn cell(&self, mi: usize) -> Cell {
        // SAFETY: callers pass the index of a stored cell's macrocell (< dims).
        let (mm, tr) = unsafe { (*self.cells.minmax.get_unchecked(mi), *self.transparent.get_unchecked(mi)) };
        Cell { min: mm[0], max: mm[1], transparent: tr != 0 }
    }

    /// The lattice index to go on from after skipping the pyramid cell of
    /// `level` that holds macrocell `c`, from index `k` inside it: the first
    /// lattice point at or after the cell's exit, a hair short of it (the point
    /// landed on is classified by itself), and never `k` again.
    #[inline(always)]
    pub(super) fn jump_from(&self, r: &VoxelRay, c: [usize; 3], level: u32, k: u64) -> u64 {
        self.land(self.cell_exit(r, c, level), k)
    }

    /// The first lattice index at or after ray parameter `t_exit`, a hair
    /// short of it, and never `k` (where the jump started) again.
    #[inline(always)]
    pub(super) fn land(&self, t_exit: f64, k: u64) -> u64 {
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
    pub(super) fn run_cells(&self, r: &VoxelRay, mut c: [usize; 3], mut mi: usize, k: u64) -> u64 {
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

}

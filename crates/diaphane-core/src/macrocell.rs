//! The macrocell grid for empty-space skipping, and volume statistics.
//!
//! A macrocell covers `CELL` voxel cells per axis of the stored box and records
//! the min and max of every voxel it touches, including the shared plane on its
//! high side, so that any trilinear sample inside it lies within [min, max].
//! NaN is ignored; a macrocell of NaN only has min = +inf, max = -inf and is
//! empty for every method.  The grid depends on the voxels only: it is built
//! once per brick and re-classified when the transfer function changes.

use rayon::prelude::*;

use crate::transfer::Table;
use crate::volume::{StridedView, Voxel};

/// Voxel cells per macrocell edge (a power of two: the walk shifts by `CELL_SHIFT`).
pub const CELL_SHIFT: u32 = 3;
pub const CELL: usize = 1 << CELL_SHIFT;

#[derive(Debug, Clone)]
pub struct MacrocellGrid {
    /// Macrocells per axis (x, y, z).
    pub dims: [usize; 3],
    /// `(min, max)` per macrocell, x fastest.
    pub minmax: Vec<[f32; 2]>,
}

impl MacrocellGrid {
    pub fn build<T: Voxel>(data: &StridedView<'_, T>) -> Self {
        let s = data.shape();
        let cells = [s[0] - 1, s[1] - 1, s[2] - 1];
        let dims = [cells[0].div_ceil(CELL), cells[1].div_ceil(CELL), cells[2].div_ceil(CELL)];
        let per_slab = dims[0] * dims[1];
        let mut minmax = vec![[f32::INFINITY, f32::NEG_INFINITY]; per_slab * dims[2]];
        minmax.par_chunks_mut(per_slab).enumerate().for_each(|(mz, slab)| {
            let z0 = mz * CELL;
            let z1 = (z0 + CELL).min(cells[2]);
            for k in z0..=z1 {
                for j in 0..s[1] {
                    // a plane shared by two macrocells along y counts for both
                    let my_lo = j.saturating_sub(1) / CELL;
                    let my_hi = (j / CELL).min(dims[1] - 1);
                    let mut i = 0usize;
                    data.for_each_row(k, j, |v| {
                        if !v.is_nan() {
                            let mx_lo = i.saturating_sub(1) / CELL;
                            let mx_hi = (i / CELL).min(dims[0] - 1);
                            for my in my_lo..=my_hi {
                                for mx in mx_lo..=mx_hi {
                                    let c = &mut slab[my * dims[0] + mx];
                                    c[0] = c[0].min(v);
                                    c[1] = c[1].max(v);
                                }
                            }
                        }
                        i += 1;
                    });
                }
            }
        });
        MacrocellGrid { dims, minmax }
    }

    pub fn len(&self) -> usize {
        self.minmax.len()
    }

    pub fn is_empty(&self) -> bool {
        self.minmax.is_empty()
    }

    /// Per-macrocell flag: 1 where the transfer function is transparent over the
    /// cell's whole value range (composite skips it), else 0.
    pub fn classify(&self, table: &Table) -> Vec<u8> {
        self.minmax
            .par_iter()
            .with_min_len(4096)
            .map(|c| table.transparent_over(c[0], c[1]) as u8)
            .collect()
    }
}

/// Finite min, max and the number of NaN voxels (None for the range if all are non-finite).
pub fn value_range<T: Voxel>(data: &StridedView<'_, T>) -> (Option<(f32, f32)>, u64) {
    let s = data.shape();
    let (lo, hi, nans) = (0..s[2])
        .into_par_iter()
        .map(|k| {
            let (mut lo, mut hi, mut nans) = (f32::INFINITY, f32::NEG_INFINITY, 0u64);
            for j in 0..s[1] {
                data.for_each_row(k, j, |v| {
                    if v.is_finite() {
                        lo = lo.min(v);
                        hi = hi.max(v);
                    } else if v.is_nan() {
                        nans += 1;
                    }
                });
            }
            (lo, hi, nans)
        })
        .reduce(
            || (f32::INFINITY, f32::NEG_INFINITY, 0),
            |a, b| (a.0.min(b.0), a.1.max(b.1), a.2 + b.2),
        );
    ((lo <= hi).then_some((lo, hi)), nans)
}

/// Histogram of finite values over `[lo, hi]` into `bins` bins.
pub fn histogram<T: Voxel>(data: &StridedView<'_, T>, lo: f32, hi: f32, bins: usize) -> Vec<u64> {
    let s = data.shape();
    let scale = if hi > lo { bins as f32 / (hi - lo) } else { 0.0 };
    (0..s[2])
        .into_par_iter()
        .map(|k| {
            let mut h = vec![0u64; bins];
            for j in 0..s[1] {
                data.for_each_row(k, j, |v| {
                    if v.is_finite() && v >= lo && v <= hi {
                        let b = (((v - lo) * scale) as usize).min(bins - 1);
                        h[b] += 1;
                    }
                });
            }
            h
        })
        .reduce(
            || vec![0u64; bins],
            |mut a, b| {
                for (x, y) in a.iter_mut().zip(b) {
                    *x += y;
                }
                a
            },
        )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn macrocells_include_the_shared_plane() {
        // 17 voxels along x = 16 cells = 2 macrocells; plane 8 belongs to both
        let (nx, ny, nz) = (17, 2, 2);
        let mut data = vec![0.0f32; nx * ny * nz];
        data[8] = 5.0;
        data[16] = f32::NAN;
        let v = StridedView::from_slice(&data, [nx, ny, nz]).unwrap();
        let g = MacrocellGrid::build(&v);
        assert_eq!(g.dims, [2, 1, 1]);
        assert_eq!(g.minmax[0], [0.0, 5.0]);
        assert_eq!(g.minmax[1], [0.0, 5.0]);
        let (r, nans) = value_range(&v);
        assert_eq!(r, Some((0.0, 5.0)));
        assert_eq!(nans, 1);
    }
}

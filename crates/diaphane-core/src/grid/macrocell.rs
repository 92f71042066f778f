//! The macrocell grid for empty-space skipping, and volume statistics.
//!
//! A macrocell covers `2^shift` voxel cells per axis of the stored box and records
//! the min and max of every voxel it touches, including the shared plane on its
//! high side, so that any trilinear sample inside it lies within [min, max].
//! NaN is ignored; a macrocell of NaN only has min = +inf, max = -inf and is
//! empty for every method.  The grid depends on the voxels only: it is built
//! once per brick and re-classified when the transfer function changes.

use rayon::prelude::*;

use crate::grid::volume::{StridedView, Voxel};
use crate::scene::transfer::Table;

/// Macrocell edge (voxel cells) for bricks of up to [`SMALL_BRICK`] voxels: finer
/// cells skip more space in small volumes.
pub const CELL_SHIFT_SMALL: u32 = 2;
/// Macrocell edge for larger bricks: with eight samples computed at once, a
/// batch costs less than a jump, and fewer, larger cells render faster (8³ vs 4³
/// on the benches/bench_vtk.py scene, 256³: 5% at 512², 4% at 1024², one thread).
pub const CELL_SHIFT_LARGE: u32 = 3;
pub const SMALL_BRICK: usize = 128 * 128 * 128;

/// The macrocell edge (as a shift) used for a brick of `shape` voxels.
pub fn cell_shift_for(shape: [usize; 3]) -> u32 {
    if shape[0] * shape[1] * shape[2] <= SMALL_BRICK {
        CELL_SHIFT_SMALL
    } else {
        CELL_SHIFT_LARGE
    }
}

#[derive(Debug, Clone)]
pub struct MacrocellGrid {
    /// Voxel cells per macrocell edge, as a power of two.
    pub shift: u32,
    /// Macrocells per axis (x, y, z).
    pub dims: [usize; 3],
    /// `(min, max)` per macrocell, x fastest.
    pub minmax: Vec<[f32; 2]>,
    /// Coarser levels: level `l` (from 1) merges `2^l` macrocells per axis, so a
    /// ray in a large empty region jumps it at once instead of cell by cell.
    pub upper: Vec<Level>,
}

/// One coarser level of the macrocell pyramid.
#[derive(Debug, Clone)]
pub struct Level {
    pub dims: [usize; 3],
    pub minmax: Vec<[f32; 2]>,
}

impl Level {
    /// Index of the cell holding base macrocell `m`, this being level `n` of
    /// [`MacrocellGrid::upper`] (cells of 2^(n+1) macrocells per axis).
    #[inline(always)]
    pub fn index_of(&self, n: usize, m: [usize; 3]) -> usize {
        let s = n + 1;
        (m[0] >> s) + self.dims[0] * ((m[1] >> s) + self.dims[1] * (m[2] >> s))
    }
}

/// Levels above the base grid (each halves the dims, rounding up).
pub const MAX_UPPER_LEVELS: usize = 5;

fn coarsen(dims: [usize; 3], minmax: &[[f32; 2]]) -> Level {
    let nd = [dims[0].div_ceil(2), dims[1].div_ceil(2), dims[2].div_ceil(2)];
    let mut out = vec![[f32::INFINITY, f32::NEG_INFINITY]; nd[0] * nd[1] * nd[2]];
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                let c = minmax[x + dims[0] * (y + dims[1] * z)];
                let o = &mut out[x / 2 + nd[0] * (y / 2 + nd[1] * (z / 2))];
                o[0] = o[0].min(c[0]);
                o[1] = o[1].max(c[1]);
            }
        }
    }
    Level { dims: nd, minmax: out }
}

fn pyramid(dims: [usize; 3], minmax: &[[f32; 2]]) -> Vec<Level> {
    let mut upper: Vec<Level> = Vec::new();
    let (mut d, mut mm) = (dims, minmax);
    while upper.len() < MAX_UPPER_LEVELS && d.iter().any(|&n| n > 1) {
        upper.push(coarsen(d, mm));
        let last = upper.last().expect("just pushed");
        d = last.dims;
        mm = &last.minmax;
    }
    upper
}

impl MacrocellGrid {
    pub fn build<T: Voxel>(data: &StridedView<'_, T>) -> Self {
        Self::build_with(data, cell_shift_for(data.shape()))
    }

    pub fn build_with<T: Voxel>(data: &StridedView<'_, T>, shift: u32) -> Self {
        let s = data.shape();
        let cell = 1usize << shift;
        let cells = [s[0] - 1, s[1] - 1, s[2] - 1];
        let dims = Self::dims_for(s, shift);
        let per_slab = dims[0] * dims[1];
        let mut minmax = vec![[f32::INFINITY, f32::NEG_INFINITY]; per_slab * dims[2]];
        let stride_x = data.strides()[0];
        minmax.par_chunks_mut(per_slab).enumerate().for_each(|(mz, slab)| {
            let (z0, z1) = (mz * cell, ((mz + 1) * cell).min(cells[2]));
            for my in 0..dims[1] {
                let (y0, y1) = (my * cell, ((my + 1) * cell).min(cells[1]));
                for mx in 0..dims[0] {
                    let (x0, x1) = (mx * cell, ((mx + 1) * cell).min(cells[0]));
                    // planes x0..=x1 etc.: the shared high-side planes are included
                    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
                    for k in z0..=z1 {
                        for j in y0..=y1 {
                            let base = data.offset(x0, j, k);
                            for i in 0..=(x1 - x0) {
                                // SAFETY: x0 + i <= x1 < nx, j < ny, k < nz
                                let v = unsafe { data.at_offset(base + i as isize * stride_x) };
                                // comparisons are false for NaN, which the grid ignores
                                if v < lo {
                                    lo = v;
                                }
                                if v > hi {
                                    hi = v;
                                }
                            }
                        }
                    }
                    slab[my * dims[0] + mx] = [lo, hi];
                }
            }
        });
        let upper = pyramid(dims, &minmax);
        MacrocellGrid { shift, dims, minmax, upper }
    }

    /// Macrocells per axis for a stored box of `shape` voxels.
    pub fn dims_for(shape: [usize; 3], shift: u32) -> [usize; 3] {
        let cell = 1usize << shift;
        [(shape[0] - 1).div_ceil(cell), (shape[1] - 1).div_ceil(cell), (shape[2] - 1).div_ceil(cell)]
    }

    pub fn len(&self) -> usize {
        self.minmax.len()
    }

    pub fn is_empty(&self) -> bool {
        self.minmax.is_empty()
    }

    /// Classify every macrocell, and every cell of the coarser levels, against a
    /// transfer function table.
    pub fn classify(&self, table: &Table) -> Classification {
        let transparent: Vec<u8> = self
            .minmax
            .par_iter()
            .with_min_len(4096)
            .map(|c| table.transparent_over(c[0], c[1]) as u8)
            .collect();
        let upper: Vec<Vec<u8>> = self
            .upper
            .iter()
            .map(|l| l.minmax.iter().map(|c| table.transparent_over(c[0], c[1]) as u8).collect())
            .collect();
        let [d0, d1, _] = self.dims;
        let climb = (0..transparent.len())
            .into_par_iter()
            .with_min_len(4096)
            .map(|mi| {
                if transparent[mi] == 0 {
                    return 0;
                }
                let m = [mi % d0, (mi / d0) % d1, mi / (d0 * d1)];
                let mut level = 0;
                while level < self.upper.len() {
                    if upper[level][self.upper[level].index_of(level, m)] == 0 {
                        break;
                    }
                    level += 1;
                }
                (level + 1) as u8
            })
            .collect();
        Classification { transparent, upper, climb }
    }
}

/// A macrocell grid classified against one transfer function.
#[derive(Debug, Clone, Default)]
pub struct Classification {
    /// 1 where the transfer function is transparent over the macrocell's whole
    /// range (composite skips it), else 0.
    pub transparent: Vec<u8>,
    /// The same per level of [`MacrocellGrid::upper`].
    pub upper: Vec<Vec<u8>>,
    /// Per macrocell, 0 where it is not transparent, else 1 + the number of
    /// pyramid levels above it whose cell holding it is transparent too: the
    /// level a composite ray jumps from, read with one load.
    pub climb: Vec<u8>,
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
        let g = MacrocellGrid::build_with(&v, 3);
        assert_eq!(g.dims, [2, 1, 1]);
        assert_eq!(g.minmax[0], [0.0, 5.0]);
        assert_eq!(g.minmax[1], [0.0, 5.0]);
        assert_eq!(g.upper.len(), 1);
        assert_eq!(g.upper[0].dims, [1, 1, 1]);
        assert_eq!(g.upper[0].minmax[0], [0.0, 5.0]);
        let (r, nans) = value_range(&v);
        assert_eq!(r, Some((0.0, 5.0)));
        assert_eq!(nans, 1);
    }
}

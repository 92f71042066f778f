//! A bricked float32 copy of a stored box, for sampling at any ray angle with
//! few cache misses.
//!
//! The caller's voxels are x-fastest, so a ray that runs along y or z touches a
//! new cache line (and every few samples a new page) at each step, while one
//! along x stays in a line.  Here the cells are grouped into bricks of
//! [`BRICK_CELLS`]³ cells, each stored contiguously as its
//! `(BRICK_CELLS + 1)`³ voxels (the planes shared with the next brick are
//! repeated), so every cell's eight corners lie in one brick, at the same
//! offsets from its first corner whatever the brick: a ray at any angle reads
//! a few kilobytes per brick it crosses.  Values are converted to float32
//! exactly (every native voxel type is), so sampling the copy gives the bits
//! sampling the original gives, and every voxel type takes the float32 batch.
//!
//! The copy costs `(17/16)³ · 4` bytes per voxel (4.8 bytes: 1.2 times a
//! float32 volume, 4.8 times a uint8 one); the caller builds it once per stored
//! box within a memory budget ([`BrickedVolume::bytes_for`]).  Measured on the
//! benches/bench_speed.py scenes (256³, one thread, an orbit of eight views):
//! 21% less time on scene A, 13% on the bench scene; bricks of 8³ cells were
//! as fast, of 4³ slower (more arithmetic per offset).

use rayon::prelude::*;

use crate::grid::volume::{StridedView, Voxel};

/// Cells per brick edge, as a power of two.
pub const BRICK_SHIFT: u32 = 4;
/// Cells per brick edge.
pub const BRICK_CELLS: usize = 1 << BRICK_SHIFT;
/// Voxels per brick edge.
pub const BRICK_SIDE: usize = BRICK_CELLS + 1;
/// Voxels per brick.
pub const BRICK_VOXELS: usize = BRICK_SIDE * BRICK_SIDE * BRICK_SIDE;

/// The brick (its index, x fastest, in a copy of `bricks` per axis) holding
/// local cell `l`, and the cell's index in it per axis.
#[inline(always)]
fn brick_of(bricks: [usize; 3], l: [usize; 3]) -> (usize, [usize; 3]) {
    let b = l.map(|v| v >> BRICK_SHIFT);
    ((b[2] * bricks[1] + b[1]) * bricks[0] + b[0], l.map(|v| v & (BRICK_CELLS - 1)))
}

/// The voxels of a stored box, bricked (see the module documentation).
#[derive(Debug, Clone)]
pub struct BrickedVolume {
    /// Shape of the stored box it copies (voxels per axis).
    pub shape: [usize; 3],
    /// Bricks per axis.
    pub bricks: [usize; 3],
    data: Vec<f32>,
}

impl BrickedVolume {
    /// Bricks per axis for a stored box of `shape` voxels.
    pub fn bricks_for(shape: [usize; 3]) -> [usize; 3] {
        shape.map(|n| (n.max(2) - 1).div_ceil(BRICK_CELLS))
    }

    /// Bytes the copy of a stored box of `shape` voxels takes.
    pub fn bytes_for(shape: [usize; 3]) -> u64 {
        let b = Self::bricks_for(shape);
        (b[0] * b[1] * b[2] * BRICK_VOXELS * std::mem::size_of::<f32>()) as u64
    }

    pub fn build<T: Voxel>(data: &StridedView<'_, T>) -> Self {
        let shape = data.shape();
        let bricks = Self::bricks_for(shape);
        let mut out = vec![0.0f32; bricks[0] * bricks[1] * bricks[2] * BRICK_VOXELS];
        out.par_chunks_mut(BRICK_VOXELS).enumerate().for_each(|(n, brick)| {
            let b = [n % bricks[0], (n / bricks[0]) % bricks[1], n / (bricks[0] * bricks[1])];
            let lo = b.map(|v| v * BRICK_CELLS);
            // the last brick along an axis may hold fewer planes (the rest stays 0, never read)
            let len = [0, 1, 2].map(|a| BRICK_SIDE.min(shape[a] - lo[a]));
            for k in 0..len[2] {
                for j in 0..len[1] {
                    let base = data.offset(lo[0], lo[1] + j, lo[2] + k);
                    let row = &mut brick[(k * BRICK_SIDE + j) * BRICK_SIDE..][..len[0]];
                    for (i, v) in row.iter_mut().enumerate() {
                        // SAFETY: lo + (i, j, k) lies inside the view (len clips it).
                        *v = unsafe { data.at_offset(base + i as isize * data.strides()[0]) };
                    }
                }
            }
        });
        BrickedVolume { shape, bricks, data: out }
    }

    pub fn as_ptr(&self) -> *const f32 {
        self.data.as_ptr()
    }

    /// Element offset of the first corner of local cell `l` (each index below
    /// the last plane of its axis).
    #[inline(always)]
    pub fn cell_offset(&self, l: [usize; 3]) -> usize {
        let (n, i) = brick_of(self.bricks, l);
        n * BRICK_VOXELS + (i[2] * BRICK_SIDE + i[1]) * BRICK_SIDE + i[0]
    }

    /// The corner `(dx, dy, dz)` (each 0 or 1) of the cell at `offset`.
    #[inline(always)]
    pub fn corner(&self, offset: usize, dx: usize, dy: usize, dz: usize) -> f32 {
        self.data[offset + dx + BRICK_SIDE * (dy + BRICK_SIDE * dz)]
    }
}

/// Which cells of a [`BrickedVolume`] can give a trilinear value inside a
/// transfer function's opaque ranges ([`crate::scene::transfer::Table`]'s
/// `opaque_ranges`): one bit per cell, 128 words of 32 bits per brick of the
/// copy (cell `(x, y, z)` of a brick is bit `x + 16 y + 256 z`).  A cell's
/// trilinear values lie between the least and the greatest of its eight
/// corners (within a few units in the last place of rounding, which the test
/// widens by a relative 2^-16); a cell with a corner that is NaN or infinite
/// is always marked.  So a batch whose cells are all unmarked holds no value
/// with opacity, which the batch learns without loading a corner.
#[derive(Debug, Clone)]
pub struct VisibleCells {
    /// The ranges it was built for.
    pub ranges: [[f32; 2]; 4],
    /// Bricks per axis (those of the copy).
    pub bricks: [usize; 3],
    words: Vec<u32>,
}

/// Words of [`VisibleCells`] per brick.
pub const VISIBLE_WORDS: usize = BRICK_CELLS * BRICK_CELLS * BRICK_CELLS / 32;

impl VisibleCells {
    pub fn build(bv: &BrickedVolume, ranges: &[[f32; 2]; 4]) -> Self {
        let mut words = vec![0u32; bv.data.len() / BRICK_VOXELS * VISIBLE_WORDS];
        let (side, plane) = (BRICK_SIDE, BRICK_SIDE * BRICK_SIDE);
        words.par_chunks_mut(VISIBLE_WORDS).zip(bv.data.par_chunks(BRICK_VOXELS)).for_each(|(out, brick)| {
            // min and max without NaN handling (a NaN is caught by `bad`),
            // so that the loops below vectorise
            let min = |a: f32, b: f32| if a < b { a } else { b };
            let max = |a: f32, b: f32| if a > b { a } else { b };
            for cz in 0..BRICK_CELLS {
                for cy in 0..BRICK_CELLS {
                    // the four x rows of this row of cells: per x, their least and
                    // greatest value, and a sum that is NaN where one is not finite
                    let base = cz * plane + cy * side;
                    let rows = [0, side, plane, plane + side].map(|d| &brick[base + d..][..BRICK_SIDE]);
                    let (mut lo, mut hi, mut bad) = ([0.0f32; BRICK_SIDE], [0.0f32; BRICK_SIDE], [0.0f32; BRICK_SIDE]);
                    for x in 0..BRICK_SIDE {
                        let v = [rows[0][x], rows[1][x], rows[2][x], rows[3][x]];
                        lo[x] = min(min(v[0], v[1]), min(v[2], v[3]));
                        hi[x] = max(max(v[0], v[1]), max(v[2], v[3]));
                        bad[x] = v[0] * 0.0 + v[1] * 0.0 + v[2] * 0.0 + v[3] * 0.0;
                    }
                    let mut vis = [false; BRICK_CELLS];
                    for cx in 0..BRICK_CELLS {
                        let (a, b) = (min(lo[cx], lo[cx + 1]), max(hi[cx], hi[cx + 1]));
                        let m = max(a.abs(), b.abs()) * (1.0 / 65536.0) + f32::MIN_POSITIVE;
                        let (a, b) = (a - m, b + m);
                        let nan = bad[cx] + bad[cx + 1];
                        let mut v = nan.is_nan();
                        for r in ranges {
                            v |= a <= r[1] && b >= r[0];
                        }
                        vis[cx] = v;
                    }
                    let bits = vis.iter().enumerate().fold(0u32, |w, (cx, &v)| w | (v as u32) << cx);
                    out[cz * (BRICK_CELLS * BRICK_CELLS / 32) + cy / 2] |= bits << (16 * (cy & 1));
                }
            }
        });
        VisibleCells { ranges: *ranges, bricks: bv.bricks, words }
    }

    pub fn as_ptr(&self) -> *const u32 {
        self.words.as_ptr()
    }

    /// Whether local cell `l` is marked.
    pub fn visible(&self, l: [usize; 3]) -> bool {
        let (n, c) = brick_of(self.bricks, l);
        let bit = (n << (3 * BRICK_SHIFT)) | (c[2] << (2 * BRICK_SHIFT)) | (c[1] << BRICK_SHIFT) | c[0];
        self.words[bit >> 5] >> (bit & 31) & 1 != 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_cell_has_its_corners_in_one_brick() {
        let (nx, ny, nz) = (35, 18, 9);
        let data: Vec<u16> = (0..nx * ny * nz).map(|n| (n * 7 % 1000) as u16).collect();
        let v = StridedView::from_slice(&data, [nx, ny, nz]).unwrap();
        let b = BrickedVolume::build(&v);
        assert_eq!(b.bricks, [3, 2, 1]);
        assert_eq!(BrickedVolume::bytes_for([nx, ny, nz]), 6 * BRICK_VOXELS as u64 * 4);
        for k in 0..nz - 1 {
            for j in 0..ny - 1 {
                for i in 0..nx - 1 {
                    let off = b.cell_offset([i, j, k]);
                    for n in 0..8 {
                        let (dx, dy, dz) = (n & 1, (n >> 1) & 1, n >> 2);
                        assert_eq!(b.corner(off, dx, dy, dz), v.at(i + dx, j + dy, k + dz), "cell {i} {j} {k}");
                    }
                }
            }
        }
    }

    #[test]
    fn a_cell_left_unmarked_has_no_value_in_the_ranges() {
        let (nx, ny, nz) = (37, 21, 19);
        let mut data: Vec<f32> = (0..nx * ny * nz)
            .map(|n| {
                let (x, y, z) = ((n % nx) as f32, ((n / nx) % ny) as f32, (n / (nx * ny)) as f32);
                (0.31 * x).sin() * (0.17 * y).cos() + 0.05 * z
            })
            .collect();
        data[5 + nx * (7 + ny * 3)] = f32::NAN;
        data[30 + nx * (2 + ny * 11)] = f32::INFINITY;
        let v = StridedView::from_slice(&data, [nx, ny, nz]).unwrap();
        let bv = BrickedVolume::build(&v);
        let empty = [f32::INFINITY, f32::NEG_INFINITY];
        let ranges = [[0.20, 0.25], [-0.7, -0.69], empty, empty];
        let vc = VisibleCells::build(&bv, &ranges);
        let (mut marked, mut unmarked) = (0, 0);
        for k in 0..nz - 1 {
            for j in 0..ny - 1 {
                for i in 0..nx - 1 {
                    let c: Vec<f32> = (0..8).map(|n| v.at(i + (n & 1), j + (n >> 1 & 1), k + (n >> 2))).collect();
                    if vc.visible([i, j, k]) {
                        marked += 1;
                        continue;
                    }
                    unmarked += 1;
                    assert!(c.iter().all(|x| x.is_finite()), "cell {i} {j} {k} has a non-finite corner");
                    // trilinear values at fractions across the cell, as the kernel blends
                    for s in 0..125 {
                        let f = [s % 5, s / 5 % 5, s / 25].map(|q| q as f32 / 4.0);
                        let lerp = |a: f32, b: f32, f: f32| a * (1.0 - f) + b * f;
                        let x: Vec<f32> = (0..4).map(|n| lerp(c[2 * n], c[2 * n + 1], f[0])).collect();
                        let val = lerp(lerp(x[0], x[1], f[1]), lerp(x[2], x[3], f[1]), f[2]);
                        assert!(!ranges.iter().any(|r| val >= r[0] && val <= r[1]), "cell {i} {j} {k}: {val}");
                    }
                }
            }
        }
        assert!(marked > 100 && unmarked > 1000, "{marked} marked, {unmarked} not");
        // the cells around the NaN and the infinity are marked
        assert!(vc.visible([5, 7, 3]) && vc.visible([4, 6, 2]) && vc.visible([30, 2, 11]) && vc.visible([29, 1, 10]));
    }
}

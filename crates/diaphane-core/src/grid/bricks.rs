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
        let b = l.map(|v| v >> BRICK_SHIFT);
        let i = l.map(|v| v & (BRICK_CELLS - 1));
        ((b[2] * self.bricks[1] + b[1]) * self.bricks[0] + b[0]) * BRICK_VOXELS
            + (i[2] * BRICK_SIDE + i[1]) * BRICK_SIDE
            + i[0]
    }

    /// The corner `(dx, dy, dz)` (each 0 or 1) of the cell at `offset`.
    #[inline(always)]
    pub fn corner(&self, offset: usize, dx: usize, dy: usize, dz: usize) -> f32 {
        self.data[offset + dx + BRICK_SIDE * (dy + BRICK_SIDE * dz)]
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
}

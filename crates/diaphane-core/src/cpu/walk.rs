//! The walk of one ray: a step looks at the macrocell of the next lattice
//! point, skips it when the method may, else takes one batch of samples
//! (eight wide with AVX2 for float32 bricks, see [`super::batch8`]).

use crate::grid::volume::Voxel;

use super::accumulate::{Accumulate, Cell};

use super::{Ctx, Loc, March, BATCH};

impl<T: Voxel> Ctx<'_, T> {
    /// One step of a march; true when the ray is finished.  With skipping, the
    /// macrocell holding point `k` is looked up: a cell the method may skip is
    /// jumped over (to the first lattice point at or after its exit, a hair
    /// short so the landing point is classified by itself), otherwise one batch
    /// of samples is taken.  `V`: the caller runs with AVX2 (1) or AVX-512 (2);
    /// float32 batches are then computed eight lanes wide, to the same bits.
    #[inline(always)]
    pub(super) fn step<A: Accumulate, const SHADE: bool, const SKIP: bool, const V: u8>(&self, m: &mut March<A>) -> bool {
        let r = &m.r;
        let k = m.k;
        let acc = &mut m.acc;
        if SKIP {
            // the cell of point k alone (its fraction is only for the scalar batch)
            let l = self.cell_of(self.point(r, k));
            let c = [l[0] >> self.shift, l[1] >> self.shift, l[2] >> self.shift];
            let mi = c[0] + self.mdims[0] * (c[1] + self.mdims[1] * c[2]);
            if A::SKIPS_TRANSPARENT {
                // the level to jump from, precomputed per classification
                // SAFETY: stored cells map to macrocells < dims, so mi is in range.
                let lv = unsafe { *self.climb.get_unchecked(mi) };
                if lv > 0 {
                    m.k = if lv == 1 { self.run_cells(r, c, mi, k) } else { self.jump_from(r, c, lv as u32 - 1, k) };
                    return m.k > m.k1;
                }
            } else if acc.skip(self.cell(mi)) {
                // climb the pyramid while the enclosing cell is skippable too
                let mut level = 0usize;
                while level < self.cells.upper.len() {
                    let l = &self.cells.upper[level];
                    let ui = l.index_of(level, c);
                    let (mm, tr) = (l.minmax[ui], self.upper_transparent[level][ui]);
                    if !acc.skip(Cell { min: mm[0], max: mm[1], transparent: tr != 0 }) {
                        break;
                    }
                    level += 1;
                }
                m.k = self.jump_from(r, c, level as u32, k);
                return m.k > m.k1;
            }
        }
        // One fixed batch from here, even past the cell's exit: sampling a cell
        // the method could have skipped changes nothing (its samples are
        // transparent, not above the max, ...), and a fixed-length batch
        // without the exit computation renders ~8% faster than stopping at the
        // exit (benches/bench_vtk.py scene, one thread; two batches per step
        // are no faster).
        self.batch::<A, SHADE, V>(m)
    }

    /// One batch of up to [`BATCH`] samples from `m.k`; true when the ray is
    /// finished.
    #[inline(always)]
    pub(super) fn batch<A: Accumulate, const SHADE: bool, const V: u8>(&self, m: &mut March<A>) -> bool {
        let r = &m.r;
        let k = m.k;
        let acc = &mut m.acc;
        let k_end = (k + BATCH as u64 - 1).min(m.k1);
        let todo = (k_end - k + 1) as usize;
        m.k = k_end + 1;
        #[cfg(target_arch = "x86_64")]
        if V >= 1 && todo == BATCH {
            if let Some(b) = &self.batch8 {
                // SAFETY: V is 1 only in the AVX2 tile loop and 2 only in the
                // AVX-512 one; batch8 is set for float32 voxels or a bricked
                // copy; points k..k+8 lie in the region.
                return unsafe { self.batch8::<A, SHADE, V>(b, m, k) };
            }
        }
        // values of a batch first (independent, branch-free work the CPU can
        // overlap), then the method's sequential pass over them
        let mut vals = [0.0f32; BATCH];
        let mut locs = [Loc { l: [0; 3], f: [0.0; 3] }; BATCH];
        for i in 0..todo {
            let l = self.locate(self.point(r, k + i as u64));
            locs[i] = l;
            vals[i] = self.value_at(self.local_offset(l.l), l.f);
        }
        for i in 0..todo {
            let v = vals[i];
            if v.is_nan() {
                continue;
            }
            m.samples += 1;
            let done = if SHADE {
                let l = locs[i];
                acc.sample(v, || self.gradient(self.global(l.l), self.local_offset(l.l), l.f))
            } else {
                acc.sample(v, || [0.0; 3])
            };
            if done {
                return true;
            }
        }
        m.k > m.k1
    }
}

//! A batch of eight samples of a float32 brick with AVX2 (AVX-512 for placing
//! the points): their values, which of them have opacity, the shading of
//! those, then the method's sequential pass over them.  Every step performs
//! the scalar path's operations lane by lane, so the image is the same bit for
//! bit whichever path renders it (the tests compare `DIAPHANE_ISA=baseline`).

use std::arch::x86_64::_mm256_setzero_ps;

use crate::grid::bricks::BRICK_SIDE;
use crate::grid::volume::Voxel;

use crate::scene::shading::Shading;

use super::accumulate::Accumulate;
use super::{shade8, simd, Ctx, March};

/// Batches with at least this many samples with opacity are composited all
/// eight lanes in a row (lanes without opacity add exactly nothing), others
/// sample by sample.
const DENSE: u32 = 3;

/// Element strides of y and z in a brick of the bricked copy.
const BSY: isize = BRICK_SIDE as isize;
const BSZ: isize = (BRICK_SIDE * BRICK_SIDE) as isize;

impl<T: Voxel> Ctx<'_, T> {
    /// The batch of points `k .. k + 8` of `m` (its next points); true when the
    /// ray is finished.
    ///
    /// # Safety
    /// The CPU has AVX2 (AVX-512 F, VL, DQ when `V` is 2); `b` is this
    /// context's lane constants (made for float32 voxels or a bricked copy), and
    /// the eight points lie in the region.
    #[inline(always)]
    pub(super) unsafe fn batch8<A: Accumulate, const SHADE: bool, const V: u8>(
        &self,
        b: &simd::Batch8,
        m: &mut March<A>,
        k: u64,
    ) -> bool {
        let r = &m.r;
        let acc = &mut m.acc;
        // the values from the bricked copy when there is one (b says so)
        let src = match (b.bricks, self.bricked) {
            (Some(_), Some(bv)) => bv.as_ptr(),
            _ => self.data.as_ptr() as *const f32,
        };
        // the visible-cell mask of the copy (read only when the values come
        // from it), for a method with the table it was built for
        let vis = match self.visible {
            Some(vc) if acc.opacity_table().is_some() => vc.as_ptr(),
            _ => std::ptr::null(),
        };
        let lanes = if V == 2 { simd::values8_512(b, src, vis, r.u0, r.du, k) } else { simd::values8(b, src, vis, r.u0, r.du, k) };
        let Some(lanes) = lanes else {
            // no cell of the batch is visible: eight finite samples without opacity
            m.samples += 8;
            return m.k > m.k1;
        };
        let (vals, finite) = (lanes.vals, lanes.finite);
        // samples before lane i, and all of them
        let upto = |i: usize| (finite & ((2u32 << i) - 1)).count_ones() as u64;
        let Some(table) = acc.opacity_table() else {
            let mut todo = finite;
            while todo != 0 {
                let i = todo.trailing_zeros() as usize;
                todo &= todo - 1;
                if acc.sample(vals[i], || [0.0; 3]) {
                    m.samples += upto(i);
                    return true;
                }
            }
            m.samples += finite.count_ones() as u64;
            return m.k > m.k1;
        };
        // few opaque intervals: a batch with no value inside them is
        // transparent, found without a table lookup
        if let Some(ranges) = table.opaque_ranges() {
            if simd::within8(ranges, &vals) == 0 {
                m.samples += finite.count_ones() as u64;
                return m.k > m.k1;
            }
        }
        let (keep, e, f, _) = simd::opaque8(table, &vals);
        let mut lit = 0u32;
        let (mut diffuse, mut spec) = ([0.0f32; 8], [0.0f32; 8]);
        if SHADE && keep != 0 {
            if let Some(&(sh, light)) = acc.shading() {
                // the gradients of the samples with opacity, then their shading
                // at once (a ray that ends inside the batch wastes a few lanes)
                let mut g = [[0.0f32; 8]; 3];
                let [sx, sy, sz] = self.strides;
                // the cell whose corner gradients are held: its offset in the copy,
                // or -1 - its offset in the brick's own voxels
                let mut cell = (i64::MIN, [_mm256_setzero_ps(); 3]);
                let mut todo = keep;
                while todo != 0 {
                    let i = todo.trailing_zeros() as usize;
                    todo &= todo - 1;
                    let inner = lanes.inner >> i & 1 != 0;
                    // where the twelve loads of an interior cell read: the copy
                    // when the cell has a cell of its brick there on every side
                    // (the corners' neighbours are then in that brick, a few
                    // cache lines; the copy holds the same voxels), else the
                    // brick's own float32 voxels (the ghost check stores the
                    // neighbour planes); the key names the cell held
                    let at = if inner && lanes.binner >> i & 1 != 0 {
                        Some((lanes.boff[i] as i64, src.offset(lanes.boff[i] as isize), BSY, BSZ))
                    } else if T::IS_F32 && sx == 1 && inner {
                        let p = (self.data.as_ptr() as *const f32).offset(lanes.off[i] as isize);
                        Some((-1 - lanes.off[i] as i64, p, sy, sz))
                    } else {
                        None
                    };
                    let gi = if let Some((key, p, ys, zs)) = at {
                        // consecutive samples in one cell share its corner gradients
                        if key != cell.0 {
                            cell = (key, shade8::corners(p, ys, zs, self.grad_scale));
                        }
                        shade8::blend(&cell.1, [lanes.f[0][i], lanes.f[1][i], lanes.f[2][i]])
                    } else {
                        let l = self.locate(self.point(r, k + i as u64));
                        self.gradient(self.global(l.l), self.local_offset(l.l), l.f)
                    };
                    for c in 0..3 {
                        g[c][i] = gi[c];
                    }
                }
                (lit, diffuse, spec) = shade8::factors(&sh, light, &g);
            }
        }
        if keep.count_ones() >= DENSE {
            // every lane's colour, then the eight in a row: no branch per lane
            let mut c = [[0.0f32; 4]; 8];
            for i in 0..8 {
                let rgba = table.rgba_at((e[i] as usize, f[i]));
                let mut rgb = [rgba[0], rgba[1], rgba[2]];
                if SHADE && lit >> i & 1 != 0 {
                    Shading::light(&mut rgb, [diffuse[i], spec[i]]);
                }
                c[i] = [rgb[0], rgb[1], rgb[2], if keep >> i & 1 != 0 { rgba[3] } else { 0.0 }];
            }
            if let Some(i) = acc.blend_batch(&c) {
                m.samples += upto(i);
                return true;
            }
        } else {
            let mut todo = keep;
            while todo != 0 {
                let i = todo.trailing_zeros() as usize;
                todo &= todo - 1;
                let x = (e[i] as usize, f[i]);
                let factors = (SHADE && lit >> i & 1 != 0).then(|| [diffuse[i], spec[i]]);
                if acc.blend_lit(x, factors) {
                    m.samples += upto(i);
                    return true;
                }
            }
        }
        m.samples += finite.count_ones() as u64;
        m.k > m.k1
    }
}

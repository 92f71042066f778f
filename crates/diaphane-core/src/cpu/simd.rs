//! Eight lattice samples of a ray at once, with AVX2 (and AVX-512 for placing
//! the points).
//!
//! The scalar walk spends most of its ~110 instructions per sample on placing
//! the sample (three f64 coordinates, their cells and fractions, the offset) and
//! on the trilinear blend; done eight lanes wide the same work takes a fraction
//! of the instructions.  Every operation is the IEEE operation the scalar path
//! performs, in the same order (no fused multiply-add, truncating conversions,
//! round-to-nearest narrowing), so all paths give the same value bit for bit —
//! the tests compare `DIAPHANE_ISA=baseline` and `=avx2` with the default.
//!
//! Only float32 bricks take this path (their corners are loaded as stored: two
//! x neighbours per 8-byte load when x is the contiguous axis, gathers
//! otherwise); element offsets must fit in i32, which [`Batch8::new`] checks.

use std::arch::x86_64::*;

use crate::grid::bricks::{BrickedVolume, BRICK_CELLS, BRICK_SHIFT, BRICK_SIDE, BRICK_VOXELS};
use crate::scene::transfer::Table;

/// What the eight-lane batch needs from the render context, as lane constants.
#[derive(Clone, Copy)]
pub(super) struct Batch8 {
    pub dt: f64,
    pub cell_hi: [i32; 3],
    pub stored_lo: [i32; 3],
    pub strides: [i32; 3],
    /// Last global cell index per axis whose corners' central differences are
    /// all two-sided: `dims - 3` (the first is 1).
    pub inner_hi: [i32; 3],
    /// Bricks per axis when the values come from the brick's
    /// [`BrickedVolume`] copy (its pointer is then the `data` of a batch).
    pub bricks: Option<[i32; 3]>,
}

/// A batch's values and where its points fell.
pub(super) struct Lanes {
    /// The trilinear values of points `k .. k + 8`.
    pub vals: [f32; 8],
    /// Bit i: `vals[i]` is not NaN.
    pub finite: u32,
    /// Element offset of each point's cell in the brick's own voxels.
    pub off: [i32; 8],
    /// Fractions of each point in its cell, per axis.
    pub f: [[f32; 8]; 3],
    /// Bit i: point i's cell is interior (see [`Batch8::inner_hi`]).
    pub inner: u32,
    /// Element offset of each point's cell in the bricked copy (when the
    /// values came from one).
    pub boff: [i32; 8],
    /// Bit i: point i's cell has a cell of its own brick of the copy on every
    /// side (brick-local index 1 ..= `BRICK_CELLS - 2` per axis), so the
    /// voxels its corner gradients difference lie in that brick; 0 without a
    /// bricked copy.
    pub binner: u32,
}

impl Batch8 {
    /// `None` when some offset in a brick of `shape` with `strides` would not fit
    /// in an i32 lane (bricks of over 2^31 elements take the scalar path), or
    /// when the voxels are not float32 (`own_f32` false) and there is no
    /// bricked copy whose offsets fit: the batch reads one or the other.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        dt: f64,
        cell_hi: [i64; 3],
        stored_lo: [i64; 3],
        shape: [usize; 3],
        strides: [isize; 3],
        dims: [i64; 3],
        bricked: Option<&BrickedVolume>,
        own_f32: bool,
    ) -> Option<Self> {
        let mut reach: i128 = 0;
        for a in 0..3 {
            reach += (strides[a].unsigned_abs() as i128) * (shape[a] as i128);
        }
        let fits = |v: i64| v >= i32::MIN as i64 && v <= i32::MAX as i64;
        if reach >= i32::MAX as i128 || !(0..3).all(|a| fits(cell_hi[a]) && fits(stored_lo[a]) && fits(dims[a])) {
            return None;
        }
        // a copy too large for i32 offsets is not used
        let bricked = bricked.filter(|bv| BrickedVolume::bytes_for(bv.shape) / 4 < i32::MAX as u64);
        if bricked.is_none() && !own_f32 {
            // the batch would read integer voxels as float32
            return None;
        }
        Some(Batch8 {
            dt,
            cell_hi: cell_hi.map(|v| v as i32),
            stored_lo: stored_lo.map(|v| v as i32),
            strides: strides.map(|v| v as i32),
            inner_hi: dims.map(|v| v as i32 - 3),
            bricks: bricked.map(|bv| bv.bricks.map(|v| v as i32)),
        })
    }
}

/// The values of lattice points `k .. k + 8` of the ray `u = u0 + (k dt) du`
/// (every point already known to lie in the region), which of them are not
/// NaN, and where they fell.
///
/// # Safety
/// The CPU must have AVX2; `data` must be the brick's float32 voxels such that
/// every stored cell's eight corners are readable at the offsets `Batch8` gives.
#[inline(always)]
pub(super) unsafe fn values8(b: &Batch8, data: *const f32, vis: *const u32, u0: [f64; 3], du: [f64; 3], k: u64) -> Option<Lanes> {
    let (l, f, inner) = place8(b, u0, du, k);
    corners8(b, data, vis, l, f, inner)
}

/// Where lattice points `k .. k + 8` of the ray fall: their local cells per
/// axis, their fractions, and which cells are interior (all-ones lanes).
///
/// # Safety
/// The CPU must have AVX2; the points lie in the region.
#[inline(always)]
unsafe fn place8(b: &Batch8, u0: [f64; 3], du: [f64; 3], k: u64) -> ([__m256i; 3], [__m256; 3], __m256i) {
    let dt = _mm256_set1_pd(b.dt);
    // (k + i) as f64 exactly, as the scalar path's i64 -> f64 conversion gives
    let kf = _mm256_set1_pd((k as i64) as f64);
    let t_lo = _mm256_mul_pd(_mm256_add_pd(kf, _mm256_setr_pd(0.0, 1.0, 2.0, 3.0)), dt);
    let t_hi = _mm256_mul_pd(_mm256_add_pd(kf, _mm256_setr_pd(4.0, 5.0, 6.0, 7.0)), dt);
    let mut l = [_mm256_setzero_si256(); 3];
    let mut f = [_mm256_setzero_ps(); 3];
    let mut inner = _mm256_set1_epi32(-1);
    for a in 0..3 {
        let (o, d) = (_mm256_set1_pd(u0[a]), _mm256_set1_pd(du[a]));
        let u_lo = _mm256_add_pd(o, _mm256_mul_pd(t_lo, d));
        let u_hi = _mm256_add_pd(o, _mm256_mul_pd(t_hi, d));
        let hi = _mm_set1_epi32(b.cell_hi[a]);
        // truncation is floor here (points of the region are >= 0), clamped to the last cell
        let g_lo = _mm_min_epi32(_mm256_cvttpd_epi32(u_lo), hi);
        let g_hi = _mm_min_epi32(_mm256_cvttpd_epi32(u_hi), hi);
        let f_lo = _mm256_cvtpd_ps(_mm256_sub_pd(u_lo, _mm256_cvtepi32_pd(g_lo)));
        let f_hi = _mm256_cvtpd_ps(_mm256_sub_pd(u_hi, _mm256_cvtepi32_pd(g_hi)));
        f[a] = _mm256_set_m128(f_hi, f_lo);
        let g = _mm256_set_m128i(g_hi, g_lo);
        inner = _mm256_and_si256(inner, interior(g, b.inner_hi[a]));
        l[a] = _mm256_sub_epi32(g, _mm256_set1_epi32(b.stored_lo[a]));
    }
    (l, f, inner)
}

/// Lanes of `g` (global cell indices) in `1 ..= inner_hi`, as all-ones lanes.
#[inline(always)]
unsafe fn interior(g: __m256i, inner_hi: i32) -> __m256i {
    _mm256_and_si256(
        _mm256_cmpgt_epi32(g, _mm256_setzero_si256()),
        _mm256_cmpgt_epi32(_mm256_set1_epi32(inner_hi + 1), g),
    )
}

/// [`values8`] with the points placed in 512-bit lanes (one register of eight
/// doubles per axis instead of two of four: fewer instructions in flight per
/// batch); the same operations, so the same bits.
///
/// # Safety
/// As [`values8`], and the CPU must have AVX-512 F, VL and DQ.
#[inline(always)]
pub(super) unsafe fn values8_512(b: &Batch8, data: *const f32, vis: *const u32, u0: [f64; 3], du: [f64; 3], k: u64) -> Option<Lanes> {
    let (l, f, inner) = place8_512(b, u0, du, k);
    corners8(b, data, vis, l, f, inner)
}

/// [`place8`] in 512-bit lanes, to the same bits.
///
/// # Safety
/// As [`place8`], and the CPU must have AVX-512 F, VL and DQ.
#[inline(always)]
unsafe fn place8_512(b: &Batch8, u0: [f64; 3], du: [f64; 3], k: u64) -> ([__m256i; 3], [__m256; 3], __m256i) {
    let kf = _mm512_set1_pd((k as i64) as f64);
    let t = _mm512_mul_pd(_mm512_add_pd(kf, _mm512_setr_pd(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0)), _mm512_set1_pd(b.dt));
    let mut l = [_mm256_setzero_si256(); 3];
    let mut f = [_mm256_setzero_ps(); 3];
    let mut inner = _mm256_set1_epi32(-1);
    for a in 0..3 {
        let u = _mm512_add_pd(_mm512_set1_pd(u0[a]), _mm512_mul_pd(t, _mm512_set1_pd(du[a])));
        let g = _mm256_min_epi32(_mm512_cvttpd_epi32(u), _mm256_set1_epi32(b.cell_hi[a]));
        f[a] = _mm512_cvtpd_ps(_mm512_sub_pd(u, _mm512_cvtepi32_pd(g)));
        inner = _mm256_and_si256(inner, interior(g, b.inner_hi[a]));
        l[a] = _mm256_sub_epi32(g, _mm256_set1_epi32(b.stored_lo[a]));
    }
    (l, f, inner)
}

/// The element offsets of cells `l` in the brick's own voxels and in the
/// array their corners are read from (the bricked copy when `b.bricks` is
/// set), which cells have a cell of their copy's brick on every side, and the
/// strides of that array; None when the visible-cell mask `vis` (non-null
/// only with a bricked copy) marks none of the cells.
///
/// # Safety
/// AVX2; as [`values8`].
#[inline(always)]
unsafe fn offsets8(b: &Batch8, vis: *const u32, l: [__m256i; 3]) -> Option<(__m256i, __m256i, __m256i, [i32; 3])> {
    let mul = |v: __m256i, s: i32| _mm256_mullo_epi32(v, _mm256_set1_epi32(s));
    let own = _mm256_add_epi32(_mm256_add_epi32(mul(l[0], b.strides[0]), mul(l[1], b.strides[1])), mul(l[2], b.strides[2]));
    let mut binner = _mm256_setzero_si256();
    let (off, strides) = match b.bricks {
        None => (own, b.strides),
        Some(nb) => {
            // cell l = BRICK_CELLS b + c along an axis sits at b * (brick
            // stride) + c * (stride in a brick) = l * (stride in a brick) +
            // b * (brick stride - BRICK_CELLS * stride in a brick); the strides
            // in a brick are 1, side and side² with side = 2^BRICK_SHIFT + 1
            // (so a shift and an add each)
            let side = BRICK_SIDE as i32;
            let times_side = |v: __m256i| _mm256_add_epi32(_mm256_slli_epi32::<{ BRICK_SHIFT as i32 }>(v), v);
            let cells = BRICK_CELLS as i32;
            let brick_stride = [BRICK_VOXELS as i32, BRICK_VOXELS as i32 * nb[0], BRICK_VOXELS as i32 * nb[0] * nb[1]];
            let mut off = _mm256_add_epi32(l[0], _mm256_add_epi32(times_side(l[1]), times_side(times_side(l[2]))));
            for a in 0..3 {
                let inner = [1, side, side * side][a];
                let b = _mm256_srli_epi32::<{ BRICK_SHIFT as i32 }>(l[a]);
                off = _mm256_add_epi32(off, mul(b, brick_stride[a] - cells * inner));
            }
            if !vis.is_null() {
                // the cells' bits in the visible-cell mask (brick n, cell c of
                // it: bit 4096 n + c), gathered as the 32-bit words holding them;
                // none set: no value of the batch can have opacity
                let m = _mm256_set1_epi32(cells - 1);
                let c = _mm256_or_si256(
                    _mm256_and_si256(l[0], m),
                    _mm256_or_si256(
                        _mm256_slli_epi32::<{ BRICK_SHIFT as i32 }>(_mm256_and_si256(l[1], m)),
                        _mm256_slli_epi32::<{ 2 * BRICK_SHIFT as i32 }>(_mm256_and_si256(l[2], m)),
                    ),
                );
                let bk = |a: usize| _mm256_srli_epi32::<{ BRICK_SHIFT as i32 }>(l[a]);
                let n = _mm256_add_epi32(bk(0), _mm256_add_epi32(mul(bk(1), nb[0]), mul(bk(2), nb[0] * nb[1])));
                let bit = _mm256_or_si256(_mm256_slli_epi32::<{ 3 * BRICK_SHIFT as i32 }>(n), c);
                let w = _mm256_i32gather_epi32::<4>(vis as *const i32, _mm256_srli_epi32::<5>(bit));
                let set = _mm256_sllv_epi32(w, _mm256_sub_epi32(_mm256_set1_epi32(31), _mm256_and_si256(bit, _mm256_set1_epi32(31))));
                if _mm256_movemask_ps(_mm256_castsi256_ps(set)) == 0 {
                    return None;
                }
            }
            // brick-local index c in 1 ..= cells - 2: (c - 1) < cells - 2 unsigned,
            // as a signed compare of c - 1 against -1 < .. < cells - 2
            binner = _mm256_set1_epi32(-1);
            for la in l {
                let c = _mm256_sub_epi32(_mm256_and_si256(la, _mm256_set1_epi32(cells - 1)), _mm256_set1_epi32(1));
                let ok = _mm256_and_si256(
                    _mm256_cmpgt_epi32(c, _mm256_set1_epi32(-1)),
                    _mm256_cmpgt_epi32(_mm256_set1_epi32(cells - 2), c),
                );
                binner = _mm256_and_si256(binner, ok);
            }
            (off, [1, side, side * side])
        }
    };
    Some((own, off, binner, strides))
}

/// The eight corners of the cells at element offsets `off` of `data` with
/// `strides`, as eight vectors in the order of
/// [`trilinear`](super::sampling::trilinear), and the offsets as an array.
///
/// # Safety
/// AVX2; every cell's eight corners readable.
#[inline(always)]
unsafe fn load8(data: *const f32, off: __m256i, [sx, sy, sz]: [i32; 3]) -> ([__m256; 8], [i32; 8]) {
    let mut o = [0i32; 8];
    _mm256_storeu_si256(o.as_mut_ptr() as *mut __m256i, off);
    let o = &o;
    let c = if sx == 1 {
        // x neighbours are adjacent: four 8-byte loads per lane beat eight
        // gathers (slow on some CPUs, microcoded on others)
        let (c0, c1) = pairs8(data, o, 0);
        let (c2, c3) = pairs8(data, o, sy as isize);
        let (c4, c5) = pairs8(data, o, sz as isize);
        let (c6, c7) = pairs8(data, o, (sy + sz) as isize);
        [c0, c1, c2, c3, c4, c5, c6, c7]
    } else {
        let at = |d: i32| _mm256_i32gather_ps::<4>(data, _mm256_add_epi32(off, _mm256_set1_epi32(d)));
        [at(0), at(sx), at(sy), at(sx + sy), at(sz), at(sx + sz), at(sy + sz), at(sx + sy + sz)]
    };
    (c, *o)
}

/// `a (1 - f) + b f` lane by lane, the scalar [`lerp`](super::sampling)'s
/// operations (exact at both ends).
///
/// # Safety
/// AVX.
#[inline(always)]
unsafe fn lerp8(a: __m256, b: __m256, f: __m256) -> __m256 {
    _mm256_add_ps(_mm256_mul_ps(a, _mm256_sub_ps(_mm256_set1_ps(1.0), f)), _mm256_mul_ps(b, f))
}

/// The trilinear values of the cells `l` (local indices per axis) at fractions
/// `f`, which are not NaN, and where the points fell.  The corners come from
/// `data` in the brick's layout, or in the bricked layout when `b.bricks` is set.
///
/// # Safety
/// As [`values8`].
#[inline(always)]
unsafe fn corners8(b: &Batch8, data: *const f32, vis: *const u32, l: [__m256i; 3], f: [__m256; 3], inner: __m256i) -> Option<Lanes> {
    let (own, off, binner, strides) = offsets8(b, vis, l)?;
    let (c, o) = load8(data, off, strides);
    let lerp = |a, b, f| lerp8(a, b, f);
    let x00 = lerp(c[0], c[1], f[0]);
    let x10 = lerp(c[2], c[3], f[0]);
    let x01 = lerp(c[4], c[5], f[0]);
    let x11 = lerp(c[6], c[7], f[0]);
    let v = lerp(lerp(x00, x10, f[1]), lerp(x01, x11, f[1]), f[2]);
    let mut out = Lanes {
        vals: [0.0; 8],
        finite: _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_ORD_Q>(v, v)) as u32,
        off: [0; 8],
        f: [[0.0; 8]; 3],
        inner: _mm256_movemask_ps(_mm256_castsi256_ps(inner)) as u32,
        boff: o,
        binner: _mm256_movemask_ps(_mm256_castsi256_ps(binner)) as u32,
    };
    _mm256_storeu_ps(out.vals.as_mut_ptr(), v);
    _mm256_storeu_si256(out.off.as_mut_ptr() as *mut __m256i, own);
    for a in 0..3 {
        _mm256_storeu_ps(out.f[a].as_mut_ptr(), f[a]);
    }
    Some(out)
}

/// Lattice points `k .. k + 8` of a ray for the pre-integrated walk: their
/// values, the field's slope along the ray at each, and where they fell
/// (local cells and fractions, as [`Ctx::locate`](super::Ctx) gives them).
pub(super) struct Slopes {
    pub vals: [f32; 8],
    pub slopes: [f32; 8],
    pub l: [[i32; 8]; 3],
    pub f: [[f32; 8]; 3],
}

/// [`Slopes`] of points `k .. k + 8` of the ray `u = u0 + (k dt) du`: the
/// value and slope of [`Ctx::value_slope`](super::Ctx) lane by lane, the same
/// operations in the same order, so the same bits (`du` narrowed to float32
/// for the slope, as the scalar path narrows it).  `V`: 2 places the points in
/// 512-bit lanes.
///
/// # Safety
/// As [`values8`] (and AVX-512 F, VL, DQ when `V` is 2).
#[inline(always)]
pub(super) unsafe fn slopes8<const V: u8>(b: &Batch8, data: *const f32, u0: [f64; 3], du: [f64; 3], k: u64) -> Slopes {
    let (l, f, _) = if V == 2 { place8_512(b, u0, du, k) } else { place8(b, u0, du, k) };
    // without a mask every batch has its corners
    let Some((_, off, _, strides)) = offsets8(b, std::ptr::null(), l) else { unreachable!() };
    let (c, _) = load8(data, off, strides);
    let lerp = |a, b, f| lerp8(a, b, f);
    let d = |i: usize, j: usize| _mm256_sub_ps(c[j], c[i]);
    let x0 = lerp(lerp(c[0], c[1], f[0]), lerp(c[2], c[3], f[0]), f[1]);
    let x1 = lerp(lerp(c[4], c[5], f[0]), lerp(c[6], c[7], f[0]), f[1]);
    let v = lerp(x0, x1, f[2]);
    let gx = lerp(lerp(d(0, 1), d(2, 3), f[1]), lerp(d(4, 5), d(6, 7), f[1]), f[2]);
    let gy = lerp(lerp(d(0, 2), d(1, 3), f[0]), lerp(d(4, 6), d(5, 7), f[0]), f[2]);
    let w = |a: usize| _mm256_set1_ps(du[a] as f32);
    let slope = _mm256_add_ps(
        _mm256_add_ps(_mm256_mul_ps(gx, w(0)), _mm256_mul_ps(gy, w(1))),
        _mm256_mul_ps(_mm256_sub_ps(x1, x0), w(2)),
    );
    let mut out = Slopes { vals: [0.0; 8], slopes: [0.0; 8], l: [[0; 8]; 3], f: [[0.0; 8]; 3] };
    _mm256_storeu_ps(out.vals.as_mut_ptr(), v);
    _mm256_storeu_ps(out.slopes.as_mut_ptr(), slope);
    for a in 0..3 {
        _mm256_storeu_si256(out.l[a].as_mut_ptr() as *mut __m256i, l[a]);
        _mm256_storeu_ps(out.f[a].as_mut_ptr(), f[a]);
    }
    out
}

/// Which of the eight segments `(front, v[0]), (v[0], v[1]), ..., (v[6],
/// v[7])` have opacity over their value range: bit i where neither end is NaN
/// and [`Table::transparent_over`] of the two values' range is false (the
/// same arithmetic lane by lane, so the same answer).
///
/// # Safety
/// The CPU must have AVX2.
#[inline(always)]
pub(super) unsafe fn open8(table: &Table, front: f32, v: &[f32; 8]) -> u32 {
    let (lo, scale, last, alpha) = table.simd_parts();
    let counts = table.nonzero_counts();
    let cur = _mm256_loadu_ps(v.as_ptr());
    // the segments' front values: front, v[0], ..., v[6]
    let prev = _mm256_blend_ps::<1>(_mm256_permutevar8x32_ps(cur, _mm256_setr_epi32(0, 0, 1, 2, 3, 4, 5, 6)), _mm256_set1_ps(front));
    let ord = _mm256_cmp_ps::<_CMP_ORD_Q>(prev, cur);
    let zero = _mm256_setzero_ps();
    // NaN lanes (masked by ord) land on entry 0: max returns its second operand
    let x = |v: __m256| _mm256_min_ps(_mm256_max_ps(_mm256_mul_ps(_mm256_sub_ps(v, _mm256_set1_ps(lo)), _mm256_set1_ps(scale)), zero), _mm256_set1_ps(last));
    let i0 = _mm256_max_epi32(_mm256_sub_epi32(_mm256_cvttps_epi32(x(_mm256_min_ps(prev, cur))), _mm256_set1_epi32(1)), _mm256_setzero_si256());
    let i1 = _mm256_min_epi32(_mm256_add_epi32(_mm256_cvttps_epi32(x(_mm256_max_ps(prev, cur))), _mm256_set1_epi32(2)), _mm256_set1_epi32(alpha.len() as i32 - 1));
    // SAFETY: 0 <= i0 and i1 + 1 <= n, the prefix counts' last index
    let above = _mm256_i32gather_epi32::<4>(counts.as_ptr() as *const i32, _mm256_add_epi32(i1, _mm256_set1_epi32(1)));
    let below = _mm256_i32gather_epi32::<4>(counts.as_ptr() as *const i32, i0);
    let shut = _mm256_castsi256_ps(_mm256_cmpeq_epi32(above, below));
    _mm256_movemask_ps(_mm256_andnot_ps(shut, ord)) as u32
}

/// Eight values classified against `table` as [`Table::coord`] and
/// [`Table::alpha_at`] do it: which have a positive step-corrected opacity (bit
/// i for `v[i]`; NaN values never), and per lane the table entry, the fraction
/// and the opacity.
///
/// # Safety
/// The CPU must have AVX2.
#[inline(always)]
pub(super) unsafe fn opaque8(table: &Table, v: &[f32; 8]) -> (u32, [i32; 8], [f32; 8], [f32; 8]) {
    let (lo, scale, last, alpha) = table.simd_parts();
    let v = _mm256_loadu_ps(v.as_ptr());
    let zero = _mm256_setzero_ps();
    // max returns its second operand for a NaN first: NaN lanes land on entry 0
    let x = _mm256_min_ps(_mm256_max_ps(_mm256_mul_ps(_mm256_sub_ps(v, _mm256_set1_ps(lo)), _mm256_set1_ps(scale)), zero), _mm256_set1_ps(last));
    let i = _mm256_min_epi32(_mm256_cvttps_epi32(x), _mm256_set1_epi32(alpha.len() as i32 - 2));
    let f = _mm256_sub_ps(x, _mm256_cvtepi32_ps(i));
    let mut o = [0i32; 8];
    _mm256_storeu_si256(o.as_mut_ptr() as *mut __m256i, i);
    // SAFETY: i <= n - 2, so entries i and i + 1 exist
    let (a0, a1) = pairs8(alpha.as_ptr(), &o, 0);
    let a = _mm256_add_ps(_mm256_mul_ps(a0, _mm256_sub_ps(_mm256_set1_ps(1.0), f)), _mm256_mul_ps(a1, f));
    let keep = _mm256_and_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(a, zero), _mm256_cmp_ps::<_CMP_ORD_Q>(v, v));
    let (mut fs, mut als) = ([0.0f32; 8], [0.0f32; 8]);
    _mm256_storeu_ps(fs.as_mut_ptr(), f);
    _mm256_storeu_ps(als.as_mut_ptr(), a);
    (_mm256_movemask_ps(keep) as u32, o, fs, als)
}

/// Which of eight values lie in one of the closed intervals `ranges` (bit i
/// for `v[i]`; NaN never): the samples that can have opacity, found without a
/// table lookup.
///
/// # Safety
/// The CPU must have AVX2.
#[inline(always)]
pub(super) unsafe fn within8(ranges: &[[f32; 2]; 4], v: &[f32; 8]) -> u32 {
    let v = _mm256_loadu_ps(v.as_ptr());
    let mut m = _mm256_setzero_ps();
    for r in ranges {
        let inside = _mm256_and_ps(
            _mm256_cmp_ps::<_CMP_GE_OQ>(v, _mm256_set1_ps(r[0])),
            _mm256_cmp_ps::<_CMP_LE_OQ>(v, _mm256_set1_ps(r[1])),
        );
        m = _mm256_or_ps(m, inside);
    }
    _mm256_movemask_ps(m) as u32
}

/// Lane i gets `(p[o[i] + d], p[o[i] + d + 1])`: the two elements of an 8-byte
/// load per lane, transposed into a vector of first and one of second elements.
///
/// # Safety
/// AVX2; both elements of every lane must be readable.
#[inline(always)]
unsafe fn pairs8(p: *const f32, o: &[i32; 8], d: isize) -> (__m256, __m256) {
    let pair = |i: usize| _mm_castsi128_ps(_mm_loadl_epi64(p.offset(o[i] as isize + d) as *const __m128i));
    let two = |i: usize, j: usize| _mm_movelh_ps(pair(i), pair(j));
    // a = lanes (0, 1 | 4, 5), b = lanes (2, 3 | 6, 7): the in-lane shuffles
    // below then give lanes 0..8 in order
    let a = _mm256_set_m128(two(4, 5), two(0, 1));
    let b = _mm256_set_m128(two(6, 7), two(2, 3));
    (_mm256_shuffle_ps::<0b10_00_10_00>(a, b), _mm256_shuffle_ps::<0b11_01_11_01>(a, b))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::transfer::TransferFunction;

    /// `slopes8` gives `value_slope`'s value and slope bit for bit, and the
    /// scalar walk's cells and fractions, lane by lane: from the volume's own
    /// voxels (x contiguous: pair loads; a transposed view: gathers) and from
    /// the bricked copy, on rays that cross bricks' edges, both placements.
    #[test]
    fn slopes8_is_value_slope_lane_by_lane() {
        use crate::grid::volume::StridedView;
        if !is_x86_feature_detected!("avx2") {
            return;
        }
        let avx512 = is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512vl") && is_x86_feature_detected!("avx512dq");
        let n = [37usize, 21, 19];
        let data: Vec<f32> = (0..n[0] * n[1] * n[2]).map(|i| (i as f32 * 0.37).sin() * 3.0 + (i % 7) as f32 * 0.11).collect();
        let own = StridedView::from_slice(&data, n).unwrap();
        // the same voxels stored z fastest: strided x, gathered corners
        let mut zfast = vec![0.0f32; data.len()];
        for k in 0..n[2] {
            for j in 0..n[1] {
                for i in 0..n[0] {
                    zfast[(i * n[1] + j) * n[2] + k] = own.at(i, j, k);
                }
            }
        }
        let bv = BrickedVolume::build(&own);
        let dims = n.map(|v| v as i64);
        let cell_hi = dims.map(|v| v - 2);
        let own_strides = [1isize, n[0] as isize, (n[0] * n[1]) as isize];
        let z_strides = [(n[1] * n[2]) as isize, n[2] as isize, 1];
        let dt = 0.37;
        let mut state = 0x2545f4914f6cdd1du64;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut lanes = 0;
        for case in 0..600 {
            let (src, strides, bricked): (*const f32, [isize; 3], Option<&BrickedVolume>) = match case % 3 {
                0 => (data.as_ptr(), own_strides, None),
                1 => (zfast.as_ptr(), z_strides, None),
                _ => (bv.as_ptr(), own_strides, Some(&bv)),
            };
            let b = Batch8::new(dt, cell_hi, [0; 3], n, strides, dims, bricked, true).unwrap();
            assert_eq!(b.bricks.is_some(), bricked.is_some());
            // a ray whose points k .. k + 8 stay inside the box
            let du = [next() - 0.5, next() - 0.5, next() - 0.5];
            let k = (next() * 50.0) as u64;
            let reach = 8.0 * dt + k as f64 * dt;
            let u0: [f64; 3] = std::array::from_fn(|a| {
                let lo = (-du[a] * reach).max(0.0) + 0.01;
                let hi = (dims[a] - 1) as f64 - (du[a] * reach).max(0.0) - 0.01;
                lo + next() * (hi - lo)
            });
            for v in [1u8, 2] {
                if v == 2 && !avx512 {
                    continue;
                }
                // SAFETY: AVX2 (and AVX-512 for 2) checked; the points lie in the box
                let got = unsafe { if v == 2 { slopes8::<2>(&b, src, u0, du, k) } else { slopes8::<1>(&b, src, u0, du, k) } };
                for i in 0..8 {
                    let t = ((k + i as u64) as i64) as f64 * dt;
                    let u: [f64; 3] = std::array::from_fn(|a| u0[a] + t * du[a]);
                    let g: [usize; 3] = std::array::from_fn(|a| (u[a] as i64).min(cell_hi[a]) as usize);
                    let f: [f32; 3] = std::array::from_fn(|a| (u[a] - g[a] as f64) as f32);
                    let c: [f32; 8] = std::array::from_fn(|m| own.at(g[0] + (m & 1), g[1] + ((m >> 1) & 1), g[2] + (m >> 2)));
                    let (val, slope) = super::super::sampling::value_slope_of(c, f, du);
                    assert_eq!(got.vals[i].to_bits(), val.to_bits(), "case {case} V {v} lane {i}: value");
                    assert_eq!(got.slopes[i].to_bits(), slope.to_bits(), "case {case} V {v} lane {i}: slope");
                    for a in 0..3 {
                        assert_eq!(got.l[a][i] as usize, g[a]);
                        assert_eq!(got.f[a][i].to_bits(), f[a].to_bits());
                    }
                    lanes += 1;
                }
            }
        }
        assert!(lanes >= 4800);
    }

    /// `open8` finds exactly the segments `transparent_over` (and the NaN
    /// test) lets through, on values inside, outside and at the edges of the
    /// domain, NaN included, for transfer functions with narrow bands, a
    /// ramp and none at all.
    #[test]
    fn open8_is_the_scalar_transparency_test_lane_by_lane() {
        if !is_x86_feature_detected!("avx2") {
            return; // the eight-lane path is not taken on this CPU either
        }
        let tfs = [
            vec![(0.0, 0.0), (0.40, 0.0), (0.50, 0.20), (0.60, 0.0), (0.85, 0.0), (1.0, 0.05)],
            vec![(0.0, 0.0), (1.0, 1.0)],
            vec![(0.0, 0.0), (0.299, 0.0), (0.3, 0.7), (0.301, 0.0), (1.0, 0.0)],
            vec![(0.0, 0.0), (1.0, 0.0)],
            vec![(0.0, 0.6), (0.1, 0.0), (1.0, 0.0)],
        ];
        let mut state = 0x9e3779b97f4a7c15u64;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 40) as f32 / (1u64 << 24) as f32
        };
        let (mut open_seen, mut shut_seen) = (0, 0);
        for op in tfs {
            let tf = TransferFunction { colors: vec![(0.0, [1.0; 3]), (1.0, [1.0; 3])], opacities: op, domain: (-0.2, 1.3) };
            let table = tf.bake(256, 1.0).unwrap();
            for case in 0..4000 {
                let mut v = [0.0f32; 9];
                for x in v.iter_mut() {
                    let u = next();
                    // mostly close to the previous value, as along a ray; some jumps,
                    // values beyond the domain and NaN
                    *x = match case % 7 {
                        0 => u * 2.0 - 0.5,
                        1 if u < 0.1 => f32::NAN,
                        2 if u < 0.1 => [f32::INFINITY, f32::NEG_INFINITY, -0.0, 0.0, 3.0e38, -3.0e38, -0.2, 1.3][(u * 80.0) as usize % 8],
                        _ => 0.3 + 0.4 * u,
                    };
                }
                let want: u32 = (0..8)
                    .map(|i| {
                        let (a, b) = (v[i], v[i + 1]);
                        let shut = a.is_nan() || b.is_nan() || table.transparent_over(a.min(b), a.max(b));
                        (!shut as u32) << i
                    })
                    .sum();
                let back: [f32; 8] = std::array::from_fn(|i| v[i + 1]);
                // SAFETY: AVX2 checked above
                let got = unsafe { open8(&table, v[0], &back) };
                assert_eq!(got, want, "values {v:?}");
                open_seen += want.count_ones();
                shut_seen += 8 - want.count_ones();
            }
        }
        assert!(open_seen > 1000 && shut_seen > 1000, "both kinds of segment were tried");
    }
}

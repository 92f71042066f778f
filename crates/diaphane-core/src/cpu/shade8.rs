//! Shading an eight-lane batch with AVX: a sample's gradient from the eight
//! corner gradients of its cell (three eight-lane vectors, one per component)
//! and their trilinear blend, then the Blinn–Phong factors of all eight
//! samples at once.
//!
//! The scalar path computes each corner's central differences separately, 48
//! voxel loads per sample.  An interior cell (every corner's neighbours inside
//! the domain, none on its faces, where differences are one-sided) has all of
//! them in twelve loads: four rows of four voxels along x through the cell's
//! corners, and eight pairs for the rows beyond it in y and z.  Every lane
//! performs the scalar operations in the scalar order (difference, then scale;
//! lerps `a (1 - f) + b f` along x, y, z), so the gradient is the same bit for
//! bit; consecutive samples in one cell reuse its corner gradients.  The
//! twelve loads read the bricked copy when the cell has a cell of its own
//! brick on every side (then all of them lie in that brick's few cache lines),
//! else the brick's own voxels.
//!
//! The factors likewise take the operations of [`Shading::factors`] lane by
//! lane, so a batch shades exactly as the scalar path does.
//!
//! Lane order of a corner vector, per 128-bit half `dy` (0 low, 1 high): the
//! corners `(dx, dz)` = (0, 0), (1, 0), (0, 1), (1, 1).

use std::arch::x86_64::*;

use crate::scene::shading::Shading;

/// Corner gradients of one cell: x, y and z components.
pub(super) type Corners = [__m256; 3];

/// The eight corner gradients of the interior cell whose low corner is at `p`
/// (x contiguous; `sy`, `sz` element strides), scaled by `scale` per axis.
///
/// # Safety
/// AVX2; the voxels one plane beyond the cell on every side (x from -1 to +2,
/// likewise y and z) must be readable.
#[inline(always)]
pub(super) unsafe fn corners(p: *const f32, sy: isize, sz: isize, scale: [f32; 3]) -> Corners {
    // rows along x through the four corners (dy, dz), from x = -1 to x = 2
    let row = |dy: isize, dz: isize| _mm_loadu_ps(p.offset(dy * sy + dz * sz - 1));
    // the two voxels x = 0, 1 of a row beyond the cell
    let pair = |dy: isize, dz: isize| _mm_castsi128_ps(_mm_loadl_epi64(p.offset(dy * sy + dz * sz) as *const __m128i));
    let (r00, r10, r01, r11) = (row(0, 0), row(1, 0), row(0, 1), row(1, 1));
    let both = |lo: __m128, hi: __m128| _mm256_set_m128(hi, lo);
    // x: v(x + 1) - v(x - 1) = elements (2, 3) - (0, 1) of each row
    let a = both(r00, r10);
    let b = both(r01, r11);
    let x_hi = _mm256_shuffle_ps::<0b11_10_11_10>(a, b);
    let x_lo = _mm256_shuffle_ps::<0b01_00_01_00>(a, b);
    // the middle elements (1, 2) of two rows, side by side
    let mid = |u: __m128, v: __m128| _mm_shuffle_ps::<0b10_01_10_01>(u, v);
    // y: for dy = 0, rows y = 1 minus y = -1; for dy = 1, y = 2 minus y = 0
    let y_hi = both(mid(r10, r11), _mm_movelh_ps(pair(2, 0), pair(2, 1)));
    let y_lo = both(_mm_movelh_ps(pair(-1, 0), pair(-1, 1)), mid(r00, r01));
    // z: per dy, [z = 1 minus z = -1 (dz = 0), z = 2 minus z = 0 (dz = 1)]
    let z_hi = both(_mm_movelh_ps(mid(r01, r01), pair(0, 2)), _mm_movelh_ps(mid(r11, r11), pair(1, 2)));
    let z_lo = both(_mm_movelh_ps(pair(0, -1), mid(r00, r00)), _mm_movelh_ps(pair(1, -1), mid(r10, r10)));
    let d = |hi: __m256, lo: __m256, s: f32| _mm256_mul_ps(_mm256_sub_ps(hi, lo), _mm256_set1_ps(s));
    [d(x_hi, x_lo, scale[0]), d(y_hi, y_lo, scale[1]), d(z_hi, z_lo, scale[2])]
}

/// The trilinear blend of a cell's corner gradients at fractions `f`, in the
/// scalar blend's order: along x, then y, then z.
///
/// # Safety
/// AVX2.
#[inline(always)]
pub(super) unsafe fn blend(c: &Corners, f: [f32; 3]) -> [f32; 3] {
    let one = _mm256_set1_ps(1.0);
    let lerp8 = |a: __m256, b: __m256, f: f32| {
        let f = _mm256_set1_ps(f);
        _mm256_add_ps(_mm256_mul_ps(a, _mm256_sub_ps(one, f)), _mm256_mul_ps(b, f))
    };
    let lerp4 = |a: __m128, b: __m128, f: f32| {
        let f = _mm_set1_ps(f);
        _mm_add_ps(_mm_mul_ps(a, _mm_sub_ps(_mm_set1_ps(1.0), f)), _mm_mul_ps(b, f))
    };
    let [gx, gy, gz] = *c;
    // x: dx = 0 lanes against dx = 1 lanes; per half [x(dz 0), x(dz 1)] of x and of y
    let xy = lerp8(_mm256_shuffle_ps::<0b10_00_10_00>(gx, gy), _mm256_shuffle_ps::<0b11_01_11_01>(gx, gy), f[0]);
    let zz = lerp8(_mm256_shuffle_ps::<0b10_00_10_00>(gz, gz), _mm256_shuffle_ps::<0b11_01_11_01>(gz, gz), f[0]);
    // y: the dy = 0 half against the dy = 1 half
    let yxy = lerp4(_mm256_castps256_ps128(xy), _mm256_extractf128_ps::<1>(xy), f[1]);
    let yz = lerp4(_mm256_castps256_ps128(zz), _mm256_extractf128_ps::<1>(zz), f[1]);
    // z: [x, y, z] at dz = 0 against dz = 1
    let z0 = _mm_shuffle_ps::<0b00_00_10_00>(yxy, yz);
    let z1 = _mm_shuffle_ps::<0b01_01_11_01>(yxy, yz);
    let mut out = [0.0f32; 4];
    _mm_storeu_ps(out.as_mut_ptr(), lerp4(z0, z1, f[2]));
    [out[0], out[1], out[2]]
}

/// [`Shading::factors`] of eight samples with gradients `g` (per component,
/// lane i for sample i): which are lit, and their diffuse and specular factors.
///
/// # Safety
/// AVX2.
#[inline(always)]
pub(super) unsafe fn factors(sh: &Shading, light: [f32; 3], g: &[[f32; 8]; 3]) -> (u32, [f32; 8], [f32; 8]) {
    let [gx, gy, gz] = g.map(|c| _mm256_loadu_ps(c.as_ptr()));
    let n2 = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(gx, gx), _mm256_mul_ps(gy, gy)), _mm256_mul_ps(gz, gz));
    // lit: 0 < n2 < inf (ordered comparisons, so NaN is not lit)
    let lit = _mm256_and_ps(
        _mm256_cmp_ps::<_CMP_GT_OQ>(n2, _mm256_setzero_ps()),
        _mm256_cmp_ps::<_CMP_LT_OQ>(n2, _mm256_set1_ps(f32::INFINITY)),
    );
    let inv = _mm256_div_ps(_mm256_set1_ps(1.0), _mm256_sqrt_ps(n2));
    let l = light.map(|v| _mm256_set1_ps(v));
    let dot = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(gx, l[0]), _mm256_mul_ps(gy, l[1])), _mm256_mul_ps(gz, l[2]));
    let abs = _mm256_andnot_ps(_mm256_set1_ps(-0.0), _mm256_mul_ps(dot, inv));
    // min returns its second operand for NaN, as f32::min(NaN, 1) gives 1
    let ndl = _mm256_min_ps(abs, _mm256_set1_ps(1.0));
    let diffuse = _mm256_add_ps(_mm256_set1_ps(sh.ambient), _mm256_mul_ps(_mm256_set1_ps(sh.diffuse), ndl));
    let mut out = (_mm256_movemask_ps(lit) as u32, [0.0f32; 8], [0.0f32; 8]);
    _mm256_storeu_ps(out.1.as_mut_ptr(), diffuse);
    if sh.specular > 0.0 {
        let n = sh.shininess as u32;
        if n as f32 == sh.shininess && n <= 256 {
            // Shading::highlight's squaring, lane by lane
            let (mut r, mut b, mut e) = (_mm256_set1_ps(1.0), ndl, n);
            while e > 0 {
                if e & 1 == 1 {
                    r = _mm256_mul_ps(r, b);
                }
                b = _mm256_mul_ps(b, b);
                e >>= 1;
            }
            _mm256_storeu_ps(out.2.as_mut_ptr(), _mm256_mul_ps(_mm256_set1_ps(sh.specular), r));
        } else {
            let mut x = [0.0f32; 8];
            _mm256_storeu_ps(x.as_mut_ptr(), ndl);
            out.2 = x.map(|v| sh.specular * sh.highlight(v));
        }
    }
    out
}

//! `ln` and `exp` from arithmetic alone, for the integration lanes
//! ([`super::integrate`]): no library call and no branch, so every lane runs
//! the same operations on every instruction set (and the compiler may
//! vectorise them), within a few units in the last place of the library's.

/// `ln x` for a positive normal `x`, from arithmetic alone (no library
/// call, no branch: the same operations in every lane and on every
/// instruction set): `x = m 2^e` with `m` in `[√½, √2)`, and
/// `ln m = 2 atanh(s)`, `s = (m - 1) / (m + 1)`, `|s| <= 0.1716`, by its
/// series to `s^23` (the next term is below 2e-17 of the result).
#[inline(always)]
pub(crate) fn ln_pos(x: f64) -> f64 {
    let bits = x.to_bits();
    let mut e = ((bits >> 52) & 0x7ff) as i64 - 1023;
    let mut m = f64::from_bits((bits & 0x000f_ffff_ffff_ffff) | 0x3ff0_0000_0000_0000);
    let big = m > std::f64::consts::SQRT_2;
    m = if big { m * 0.5 } else { m };
    e += big as i64;
    let s = (m - 1.0) / (m + 1.0);
    let z = s * s;
    // sum of z^i / (2i + 1), i = 0..11, by Estrin's scheme (pairs, then
    // pairs of pairs): the same accuracy as Horner's rule here (positive
    // terms), a quarter of its chain of dependent operations
    const A: [f64; 12] = [1.0, 1.0 / 3.0, 1.0 / 5.0, 1.0 / 7.0, 1.0 / 9.0, 1.0 / 11.0, 1.0 / 13.0, 1.0 / 15.0, 1.0 / 17.0,
                          1.0 / 19.0, 1.0 / 21.0, 1.0 / 23.0];
    let p = estrin12(&A, z);
    2.0 * s * p + e as f64 * std::f64::consts::LN_2
}

/// `sum a[i] z^i` for twelve coefficients by Estrin's scheme, `a[0]` added last.
#[inline(always)]
fn estrin12(a: &[f64; 12], z: f64) -> f64 {
    let z2 = z * z;
    let z4 = z2 * z2;
    // a[1] + a[2] z + ... + a[11] z^10
    let b: [f64; 5] = std::array::from_fn(|j| a[1 + 2 * j] + a[2 + 2 * j] * z);
    let c0 = b[0] + b[1] * z2;
    let c1 = b[2] + b[3] * z2;
    let q = (c0 + c1 * z4) + (b[4] + a[11] * z2) * (z4 * z4);
    a[0] + z * q
}

/// `exp(-t)` for `t >= 0` (0 below `exp(-700)`), from arithmetic alone like
/// [`ln_pos`]: `-t = k ln 2 + r`, `|r| <= ln 2 / 2`, `exp(r)` by its Taylor
/// series to `r^15` (remainder below 1e-19), times `2^k`.
#[inline(always)]
pub(crate) fn exp_neg(t: f64) -> f64 {
    const ROUND: f64 = 6_755_399_441_055_744.0; // 1.5 · 2^52: adding it rounds to an integer
    let x = if t < 700.0 { -t } else { -700.0 };
    let kf = (x * std::f64::consts::LOG2_E + ROUND) - ROUND;
    // ln 2 in two parts (Cody and Waite): k · LN2_HI is exact for |k| < 2^11
    const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
    const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);
    let r = (x - kf * LN2_HI) - kf * LN2_LO;
    // 1 / n! for n = 0 to 15 (the last term is below 1e-18 of the sum at
    // |r| <= ln 2 / 2), by Estrin's scheme as in ln_pos
    const A: [f64; 16] = [1.0, 1.0, 0.5, 1.0 / 6.0, 1.0 / 24.0, 1.0 / 120.0, 1.0 / 720.0, 1.0 / 5_040.0, 1.0 / 40_320.0,
                          1.0 / 362_880.0, 1.0 / 3_628_800.0, 1.0 / 39_916_800.0, 1.0 / 479_001_600.0,
                          1.0 / 6_227_020_800.0, 1.0 / 87_178_291_200.0, 1.0 / 1_307_674_368_000.0];
    // (1 + r) + r^2 q, the leading terms added last (as Horner's rule does)
    let r2 = r * r;
    let r4 = r2 * r2;
    let b: [f64; 7] = std::array::from_fn(|j| A[2 + 2 * j] + A[3 + 2 * j] * r);
    let c0 = b[0] + b[1] * r2;
    let c1 = b[2] + b[3] * r2;
    let c2 = b[4] + b[5] * r2;
    let q = (c0 + c1 * r4) + (c2 + b[6] * r4) * (r4 * r4);
    let p = 1.0 + (r + r2 * q);
    let scale = f64::from_bits(((kf as i64 + 1023) as u64) << 52);
    if t < 700.0 { p * scale } else { 0.0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn own_ln_and_exp_meet_the_library() {
        let mut x = 0.3f64;
        for i in 0..200_000 {
            x = (x * 3.7 + 0.123).fract().max(1e-300);
            let v = if i % 3 == 0 { x * 1e-3 } else if i % 3 == 1 { x } else { 1.0 - x * 1e-6 };
            let (a, b) = (ln_pos(v), v.ln());
            assert!((a - b).abs() <= 1e-15 * b.abs().max(1e-3), "ln {v}: {a} vs {b}");
            let t = x * 40.0;
            let (a, b) = (exp_neg(t), (-t).exp());
            assert!((a - b).abs() <= 4e-16 * b, "exp -{t}: {a} vs {b}");
        }
        for v in [1.0, 0.5, 2.0, std::f64::consts::SQRT_2, std::f64::consts::FRAC_1_SQRT_2, f64::MIN_POSITIVE] {
            assert!((ln_pos(v) - v.ln()).abs() <= 1e-15 * v.ln().abs().max(1.0), "{v}");
        }
        assert_eq!(ln_pos(1.0), 0.0);
        assert_eq!(exp_neg(0.0), 1.0);
        assert_eq!(exp_neg(800.0), 0.0);
        assert_eq!(exp_neg(f64::INFINITY), 0.0);
    }
}

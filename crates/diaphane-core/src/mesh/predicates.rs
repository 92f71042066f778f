//! Exact signs of the few determinants the mesh renderer decides by.
//!
//! Which pixel a tetrahedron covers, which face a ray enters by and which of
//! two cells sharing a face is in front are all signs of small determinants of
//! double-precision inputs.  A floating-point evaluation gives the right sign
//! unless the value is within its rounding error of zero; only then is the
//! determinant summed again exactly, as an expansion of non-overlapping
//! doubles (error-free `two_sum` / `two_product`, after Shewchuk).  Exact signs
//! make the decisions consistent: two tetrahedra that share an edge see the
//! same side of it for every ray, so the coverage of a mesh has no cracks and
//! no pixel is covered twice.

/// Half an ulp of 1: the unit roundoff of f64.
const EPS: f64 = f64::EPSILON * 0.5;
/// Error bound factor of the 2×2 orientation (Shewchuk's `ccwerrboundA`).
pub const ERR2: f64 = (3.0 + 16.0 * EPS) * EPS;
/// Error bound factor of the 3×3 determinants here (products of three inputs,
/// three terms; generous against Shewchuk's `o3derrboundA`).
pub const ERR3: f64 = (8.0 + 64.0 * EPS) * EPS;

#[inline(always)]
fn two_sum(a: f64, b: f64) -> (f64, f64) {
    let x = a + b;
    let bv = x - a;
    let av = x - bv;
    (x, (a - av) + (b - bv))
}

#[inline(always)]
fn two_product(a: f64, b: f64) -> (f64, f64) {
    let x = a * b;
    (x, a.mul_add(b, -x))
}

/// Exact sign of the sum of `terms` (each an exact double).
fn sign_of_sum(terms: &[f64]) -> i32 {
    // grow a non-overlapping expansion one term at a time (Shewchuk's
    // Grow-Expansion); its largest component, the last non-zero one, has the
    // sign of the whole sum
    let mut e: [f64; 64] = [0.0; 64];
    let mut n = 0usize;
    for &b in terms {
        let mut q = b;
        let mut m = 0usize;
        for i in 0..n {
            let (s, h) = two_sum(q, e[i]);
            q = s;
            if h != 0.0 {
                e[m] = h;
                m += 1;
            }
        }
        if q != 0.0 {
            e[m] = q;
            m += 1;
        }
        n = m;
    }
    if n == 0 {
        0
    } else if e[n - 1] > 0.0 {
        1
    } else {
        -1
    }
}

fn sign(x: f64) -> i32 {
    (x > 0.0) as i32 - (x < 0.0) as i32
}

/// Exact sign of `a*d - b*c`.
pub fn sign_det2(a: f64, b: f64, c: f64, d: f64) -> i32 {
    let l = a * d;
    let r = b * c;
    let det = l - r;
    if det.abs() > ERR2 * (l.abs() + r.abs()) {
        return sign(det);
    }
    let (l1, l0) = two_product(a, d);
    let (r1, r0) = two_product(b, c);
    sign_of_sum(&[l0, l1, -r0, -r1])
}

/// Exact sign of the 2D orientation of `p`, `q`, `s`:
/// `(px - sx)(qy - sy) - (py - sy)(qx - sx)`, positive when `p, q, s` turn
/// counter-clockwise.  `value` is its floating-point value.
#[inline(always)]
pub fn orient2d(p: [f64; 2], q: [f64; 2], s: [f64; 2]) -> (f64, i32) {
    let l = (p[0] - s[0]) * (q[1] - s[1]);
    let r = (p[1] - s[1]) * (q[0] - s[0]);
    let det = l - r;
    if det.abs() > ERR2 * (l.abs() + r.abs()) {
        return (det, sign(det));
    }
    (det, orient2d_exact(p, q, s))
}

/// Exact sign of [`orient2d`], by expansions.
#[cold]
pub fn orient2d_exact(p: [f64; 2], q: [f64; 2], s: [f64; 2]) -> i32 {
    // px qy - py qx - px sy + py sx - sx qy + sy qx: the s_x s_y terms cancel
    let mut t = [0.0f64; 12];
    let prods = [(p[0], q[1]), (-p[1], q[0]), (-p[0], s[1]), (p[1], s[0]), (-s[0], q[1]), (s[1], q[0])];
    for (i, (a, b)) in prods.into_iter().enumerate() {
        let (h, l) = two_product(a, b);
        t[2 * i] = l;
        t[2 * i + 1] = h;
    }
    sign_of_sum(&t)
}

/// Floating-point 3×3 determinant with rows `a`, `b`, `c`, and its permanent
/// (the sum of the absolute values of its terms) for the error bound.
#[inline(always)]
fn det3_with_permanent(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> (f64, f64) {
    let m0 = b[1] * c[2] - b[2] * c[1];
    let m1 = b[0] * c[2] - b[2] * c[0];
    let m2 = b[0] * c[1] - b[1] * c[0];
    let det = a[0] * m0 - a[1] * m1 + a[2] * m2;
    let perm = a[0].abs() * ((b[1] * c[2]).abs() + (b[2] * c[1]).abs())
        + a[1].abs() * ((b[0] * c[2]).abs() + (b[2] * c[0]).abs())
        + a[2].abs() * ((b[0] * c[1]).abs() + (b[1] * c[0]).abs());
    (det, perm)
}

/// Exact sign of the 3×3 determinant with rows `a`, `b`, `c`.
pub fn sign_det3(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> i32 {
    let (det, perm) = det3_with_permanent(a, b, c);
    if det.abs() > ERR3 * perm {
        return sign(det);
    }
    det3_exact(a, b, c)
}

#[cold]
pub(crate) fn det3_exact(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> i32 {
    // a0 (b1 c2 - b2 c1) - a1 (b0 c2 - b2 c0) + a2 (b0 c1 - b1 c0): six
    // triple products, each exactly four doubles
    let terms = [
        (a[0], b[1], c[2]),
        (-a[0], b[2], c[1]),
        (-a[1], b[0], c[2]),
        (a[1], b[2], c[0]),
        (a[2], b[0], c[1]),
        (-a[2], b[1], c[0]),
    ];
    let mut t = [0.0f64; 24];
    for (i, (x, y, z)) in terms.into_iter().enumerate() {
        let (h, l) = two_product(y, z);
        let (hh, hl) = two_product(x, h);
        let (lh, ll) = two_product(x, l);
        t[4 * i..4 * i + 4].copy_from_slice(&[ll, lh, hl, hh]);
    }
    sign_of_sum(&t)
}

/// Exact sign of the 3D orientation of `p, q, r, s`:
/// `det[p - s, q - s, r - s]`, computed from the original coordinates.
pub fn orient3d(p: [f64; 3], q: [f64; 3], r: [f64; 3], s: [f64; 3]) -> i32 {
    let d = |u: [f64; 3]| [u[0] - s[0], u[1] - s[1], u[2] - s[2]];
    let (det, perm) = det3_with_permanent(d(p), d(q), d(r));
    // the differences themselves round: a wider bound (Shewchuk's o3derrboundA
    // is (7 + 56 eps) eps for this form)
    if det.abs() > 2.0 * ERR3 * perm {
        return sign(det);
    }
    orient3d_exact(p, q, r, s)
}

#[cold]
fn orient3d_exact(p: [f64; 3], q: [f64; 3], r: [f64; 3], s: [f64; 3]) -> i32 {
    // det[p - s, q - s, r - s] = det[p,q,r] - det[s,q,r] - det[p,s,r] - det[p,q,s]
    // (multilinearity, the terms with two s rows vanish); each 3×3 of inputs is
    // exact as 24 doubles
    let mut all = Vec::with_capacity(96);
    for (x, y, z, sg) in [(p, q, r, 1.0), (s, q, r, -1.0), (p, s, r, -1.0), (p, q, s, -1.0)] {
        let terms = [
            (x[0], y[1], z[2]),
            (-x[0], y[2], z[1]),
            (-x[1], y[0], z[2]),
            (x[1], y[2], z[0]),
            (x[2], y[0], z[1]),
            (-x[2], y[1], z[0]),
        ];
        for (a, b, c) in terms {
            let (h, l) = two_product(b, c);
            let (hh, hl) = two_product(sg * a, h);
            let (lh, ll) = two_product(sg * a, l);
            all.extend_from_slice(&[ll, lh, hl, hh]);
        }
    }
    sign_of_sum_vec(&all)
}

fn sign_of_sum_vec(terms: &[f64]) -> i32 {
    let mut e: Vec<f64> = Vec::with_capacity(terms.len() * 2);
    for &b in terms {
        let mut q = b;
        let mut m = 0usize;
        for i in 0..e.len() {
            let (s, h) = two_sum(q, e[i]);
            q = s;
            if h != 0.0 {
                e[m] = h;
                m += 1;
            }
        }
        e.truncate(m);
        if q != 0.0 {
            e.push(q);
        }
    }
    e.last().map_or(0, |&x| sign(x))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn near_degenerate_orientations_get_the_exact_sign() {
        // points on the line y = x, nudged by one ulp
        let s = [0.5, 0.5];
        let q = [12.0, 12.0];
        let p_on = [24.0, 24.0];
        assert_eq!(orient2d(p_on, q, s).1, 0);
        let p_up = [24.0, f64::from_bits(24.0f64.to_bits() + 1)];
        let p_dn = [24.0, f64::from_bits(24.0f64.to_bits() - 1)];
        assert_eq!(orient2d(p_up, q, s).1, -orient2d(p_dn, q, s).1);
        assert_ne!(orient2d(p_up, q, s).1, 0);
        // a triangle far from the origin: the naive formula loses the sign
        for k in 0..200 {
            let off = 1e15 + k as f64;
            let a = [off + 0.5, off + 0.5];
            let b = [off + 12.0, off + 12.0];
            let c = [off + 24.0, off + 24.0 + 2f64.powi(-2)];
            let exact = orient2d(a, b, c).1;
            // c lies above the line a-b (y > x), so a, b, c turn counter-clockwise
            assert!(exact >= 0, "{k}");
        }
    }

    #[test]
    fn det3_matches_exact_rational_cases() {
        assert_eq!(sign_det3([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]), 1);
        assert_eq!(sign_det3([1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]), 0);
        let tiny = f64::EPSILON;
        assert_eq!(sign_det3([1.0, 2.0, 3.0], [2.0, 4.0, 6.0 + 8.0 * tiny], [0.0, 0.0, 1.0]), 0);
        assert_eq!(sign_det3([1.0, 2.0, 3.0], [2.0, 4.0 + 8.0 * tiny, 6.0], [0.0, 0.0, 1.0]), 1);
        assert_eq!(det3_exact([0.1, 0.2, 0.3], [0.4, 0.5, 0.6], [0.7, 0.8, 0.9]),
            sign_det3([0.1, 0.2, 0.3], [0.4, 0.5, 0.6], [0.7, 0.8, 0.9]));
        assert_eq!(sign_det2(3.0, 1.0, 6.0, 2.0), 0);
        // 1 + 2^-52 squared minus 1 + 2^-51: exactly 2^-104 > 0, lost by rounding
        let a = 1.0 + f64::EPSILON;
        assert_eq!(a * a - (1.0 + 2.0 * f64::EPSILON), 0.0);
        assert_eq!(sign_det2(a, 1.0 + 2.0 * f64::EPSILON, 1.0, a), 1);
    }

    #[test]
    fn orient3d_of_coplanar_points_is_zero() {
        let p = [0.1, 0.7, 0.3];
        let q = [1.1, 0.7, 0.3];
        let r = [0.1, 1.7, 0.3];
        assert_eq!(orient3d(p, q, r, [0.6, 0.2, 0.3]), 0);
        assert_eq!(orient3d(p, q, r, [0.6, 0.2, 0.30000000000000004]), -orient3d(p, q, r, [0.6, 0.2, 0.29999999999999993]));
    }
}

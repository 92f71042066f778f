//! Exact integration of one ray segment in the continuous model (DESIGN §6).
//!
//! Along a segment of length `L` through a tetrahedron the value is linear,
//! `v(s) = v0 + (v1 - v0) s / L`.  The transfer function's opacity `α(v)` and
//! colour `c(v)` are linear between its points (clamped outside its domain),
//! so the segment splits at the points it crosses into pieces on which
//! `β = 1 - α` and `c` are linear in `s`.  On a piece of length `ℓ`:
//!
//! * the optical depth is closed-form: `τ = -(ℓ/u) · mean(ln β)` with
//!   `mean(ln β) = (b ln b - a ln a) / (b - a) - 1` over `β ∈ [a, b]`
//!   (a series when `a ≈ b`), so the transmittance `exp(-τ)` is exact;
//! * the emitted colour `∫ c κ T ds` (`κ = -ln β / u`, `κ T = -dT/ds`) is by
//!   parts `c_a - c_b T(ℓ) + c' ∫ T ds`: exact when the colour is constant,
//!   and otherwise needs only the mean transmittance over the piece, which is
//!   smooth and monotone: Gauss–Legendre quadrature on sub-pieces of bounded
//!   optical depth and bounded change of β (error below 1e-6 of the colour's
//!   change).
//!
//! Nothing depends on a sampling step: the result is that of the model up to
//! that quadrature, whatever the segment's length.
//!
//! Nearly every segment of a mesh lies on one piece and is *thin* (its
//! optical depth and its change of β small): then the mean transmittance is
//! Euler–Maclaurin's end-point sum ([`thin_mean`]), and that case runs in
//! lanes ([`Continuous::thin_lanes`]): several segments at once, with `ln`
//! and `exp` written in plain arithmetic ([`ln_pos`], [`exp_neg`], within a
//! few units in the last place of the library's), so the segments are
//! independent chains that the processor overlaps and the compiler
//! vectorises.  A segment's result depends on its own inputs only, never on
//! the segments it shares lanes with.

use super::fastmath::{exp_neg, ln_pos};
use crate::error::{invalid, Result};
use crate::scene::transfer::TransferFunction;

/// A piece whose extinction (per unit fraction of it) and its rate of change
/// stay below these needs no quadrature ([`thin_mean`]).
const THIN_K: f64 = 0.6;
const THIN_KP: f64 = 0.1;
/// ... and whose β changes by at most this fraction (the higher derivatives of
/// `k` grow with it).
const THIN_RATIO: f64 = 0.1;
/// Most optical depth of one quadrature sub-piece.
const SUB_DEPTH: f64 = 1.0;
/// Most that β may change by (as a ratio) over one quadrature sub-piece.
const BETA_RATIO: f64 = 1.5;
/// Three-point Gauss–Legendre rule on a unit interval: (offset of the outer
/// nodes from the centre, their weight), (0, the centre's weight).
const GL3: [(f64, f64); 2] = [(0.387_298_334_620_741_7, 5.0 / 18.0), (0.0, 8.0 / 18.0)];
/// The transmittance below which the rest of a segment adds nothing visible.
const OPAQUE: f64 = 1e-14;

/// The transfer function as the continuous model reads it.
#[derive(Debug, Clone)]
pub struct Continuous {
    /// Piece boundaries in value: the domain's ends and every point inside.
    knots: Vec<f64>,
    inv_u: f64,
    /// The piece at the start of each of [`BUCKETS`] equal value intervals
    /// of the domain: finding a value's piece is then a short scan.
    bucket: Vec<u32>,
    bucket_scale: f64,
    /// The pieces between consecutive knots.
    pieces: Vec<Piece>,
}

/// One piece of the transfer function: its value interval, `1 / width`, and
/// `β = 1 - α` and the colour at its two ends (limits from inside the piece,
/// so steps in the transfer function stay steps).
#[derive(Debug, Clone, Copy)]
struct Piece {
    k0: f64,
    k1: f64,
    inv_width: f64,
    beta: [f64; 2],
    color: [[f64; 3]; 2],
}

impl Piece {
    /// β and colour at `v` (the piece's linear function; its end values beyond it).
    #[inline(always)]
    fn at(&self, v: f64) -> (f64, [f64; 3]) {
        let f = ((v - self.k0) * self.inv_width).clamp(0.0, 1.0);
        let [b0, b1] = self.beta;
        let [c0, c1] = self.color;
        (
            b0 + (b1 - b0) * f,
            [c0[0] + (c1[0] - c0[0]) * f, c0[1] + (c1[1] - c0[1]) * f, c0[2] + (c1[2] - c0[2]) * f],
        )
    }
}

const BUCKETS: usize = 256;

/// The values of a piecewise-linear function of `points` at the two ends of
/// `[a, b]`, an interval no point lies strictly inside.
fn ends<const N: usize>(points: &[(f64, [f64; N])], a: f64, b: f64) -> ([f64; N], [f64; N]) {
    let first = points[0];
    let last = points[points.len() - 1];
    if b <= first.0 {
        return (first.1, first.1);
    }
    if a >= last.0 {
        return (last.1, last.1);
    }
    for w in points.windows(2) {
        let (p, q) = (w[0], w[1]);
        if p.0 <= a && b <= q.0 && p.0 < q.0 {
            let at = |x: f64| {
                let f = (x - p.0) / (q.0 - p.0);
                let mut out = [0.0; N];
                for c in 0..N {
                    out[c] = p.1[c] * (1.0 - f) + q.1[c] * f;
                }
                out
            };
            return (at(a), at(b));
        }
    }
    unreachable!("the pieces are cut at every point")
}

impl Continuous {
    /// The transfer function with opacity per `unit_distance` world units.
    pub fn new(tf: &TransferFunction, unit_distance: f64) -> Result<Continuous> {
        tf.validate()?;
        if !(unit_distance > 0.0 && unit_distance.is_finite()) {
            return invalid(format!("unit_distance must be a positive length, got {unit_distance}"));
        }
        let (lo, hi) = tf.domain;
        let mut knots = vec![lo, hi];
        knots.extend(tf.colors.iter().map(|p| p.0).chain(tf.opacities.iter().map(|p| p.0)).filter(|&v| v > lo && v < hi));
        knots.sort_by(f64::total_cmp);
        knots.dedup();
        let op: Vec<(f64, [f64; 1])> = tf.opacities.iter().map(|&(v, a)| (v, [a as f64])).collect();
        let col: Vec<(f64, [f64; 3])> =
            tf.colors.iter().map(|&(v, c)| (v, [c[0] as f64, c[1] as f64, c[2] as f64])).collect();
        let mut pieces = Vec::with_capacity(knots.len() - 1);
        for w in knots.windows(2) {
            let (a0, a1) = ends(&op, w[0], w[1]);
            let (c0, c1) = ends(&col, w[0], w[1]);
            pieces.push(Piece {
                k0: w[0],
                k1: w[1],
                inv_width: 1.0 / (w[1] - w[0]),
                beta: [1.0 - a0[0], 1.0 - a1[0]],
                color: [c0, c1],
            });
        }
        let bucket_scale = BUCKETS as f64 / (hi - lo);
        let bucket = (0..BUCKETS)
            .map(|b| {
                let v = lo + b as f64 / bucket_scale;
                (knots.partition_point(|&k| k <= v).saturating_sub(1)).min(pieces.len() - 1) as u32
            })
            .collect();
        Ok(Continuous { knots, inv_u: 1.0 / unit_distance, bucket, bucket_scale, pieces })
    }

    /// Whether every value in `[lo, hi]` has zero opacity (so a segment
    /// whose values stay there adds nothing: β = 1, transmittance 1, no
    /// colour).  The range is widened by a few units in the last place, for
    /// the rounding of values interpolated inside a cell.
    pub fn transparent(&self, lo: f64, hi: f64) -> bool {
        let Some((lo, hi)) = widened(lo, hi) else { return false };
        let (p0, p1) = (self.piece_of(lo), self.piece_of(hi));
        // piece_of clamps below and above the domain, where the end pieces' end values hold
        (p0..=p1).all(|p| self.pieces[p].beta == [1.0, 1.0])
    }

    /// The piece whose open value interval holds all of `[lo, hi]` widened
    /// by a few units in the last place (as for [`Self::transparent`]), if
    /// one does: a cell whose value range that is gives every segment inside
    /// it that piece, so [`Self::thin_lanes_on`] need not look it up.
    pub fn piece_holding(&self, lo: f64, hi: f64) -> Option<usize> {
        let (lo, hi) = widened(lo, hi)?;
        let p = self.piece_of(lo);
        let pc = &self.pieces[p];
        (pc.k0 < lo && hi < pc.k1).then_some(p)
    }

    /// β and colour at `v` on piece `i` (its linear function; constant beyond the domain).
    #[inline(always)]
    fn on_piece(&self, i: usize, v: f64) -> (f64, [f64; 3]) {
        self.pieces[i].at(v)
    }

    /// The piece holding the open value interval between two knots-or-ends.
    #[inline(always)]
    fn piece_of(&self, v: f64) -> usize {
        // knots[i] <= v < knots[i + 1], clamped to the pieces there are
        let x = (v - self.knots[0]) * self.bucket_scale;
        if !(x >= 0.0) {
            return 0;
        }
        let last = self.pieces.len() - 1;
        if x >= BUCKETS as f64 {
            return last;
        }
        let mut i = self.bucket[x as usize] as usize;
        while i < last && self.knots[i + 1] <= v {
            i += 1;
        }
        i
    }

    /// Premultiplied colour and opacity of a segment of length `len` whose
    /// value runs linearly from `v0` to `v1`.
    pub fn segment(&self, v0: f64, v1: f64, len: f64) -> ([f64; 3], f64) {
        self.segment_inline(v0, v1, len)
    }

    /// [`Self::segment`], inlined into its caller (the cell projector's
    /// per-pixel loop, compiled per instruction set).
    #[inline(always)]
    pub(crate) fn segment_inline(&self, v0: f64, v1: f64, len: f64) -> ([f64; 3], f64) {
        let (c, a, ok) = self.thin_lanes::<1>([v0], [v1], [len]);
        if ok[0] {
            return (c[0], a[0]);
        }
        self.general(v0, v1, len)
    }

    /// Segments `v0[k] → v1[k]` of length `len[k]` for `N` lanes at once:
    /// those that lie on one piece of the transfer function and are thin
    /// (the conditions of [`thin_mean`]; nearly every segment of a mesh whose
    /// cells are about `unit_distance` long) are computed here, lane by lane
    /// with the same operations ([`ln_pos`], [`exp_neg`] instead of the
    /// library's, so the lanes are independent chains the processor
    /// overlaps and the compiler may vectorise); `ok[k]` is false for the
    /// others, which [`Self::segment`] computes by the general path.  A
    /// lane's result depends on its own inputs only, so
    /// `thin_lanes::<N>` and `thin_lanes::<1>` agree bit for bit.
    #[inline(always)]
    pub(crate) fn thin_lanes<const N: usize>(&self, v0: [f64; N], v1: [f64; N], len: [f64; N]) -> ([[f64; 3]; N], [f64; N], [bool; N]) {
        self.lanes_in::<N, false>(0, v0, v1, len)
    }

    /// [`Self::thin_lanes`] for segments whose values should lie strictly
    /// inside piece `p` (from [`Self::piece_holding`]): no lookup.  A lane
    /// whose values do lie there gets what `thin_lanes` gives it (the piece
    /// `thin_lanes` finds is `p`), bit for bit; the others come back not
    /// `ok`, for [`Self::segment`].
    #[inline(always)]
    pub(crate) fn thin_lanes_on<const N: usize>(&self, p: usize, v0: [f64; N], v1: [f64; N], len: [f64; N]) -> ([[f64; 3]; N], [f64; N], [bool; N]) {
        self.lanes_in::<N, true>(p, v0, v1, len)
    }

    #[inline(always)]
    fn lanes_in<const N: usize, const ON: bool>(&self, p: usize, v0: [f64; N], v1: [f64; N], len: [f64; N]) -> ([[f64; 3]; N], [f64; N], [bool; N]) {
        let fixed = &self.pieces[if ON { p } else { 0 }];
        let mut ok = [false; N];
        let (mut ba, mut bb) = ([0.5f64; N], [0.5f64; N]);
        let (mut ca, mut cb) = ([[0.0f64; 3]; N], [[0.0f64; 3]; N]);
        let mut lu = [0.0f64; N];
        for k in 0..N {
            // without branches: every lane reads its piece, the conditions
            // only pick what it keeps
            let (a, b) = (v0[k], v1[k]);
            let pc = if ON { fixed } else { &self.pieces[self.piece_of(a)] };
            // one piece, and inside the domain (beyond it the piece's end
            // values hold, which on_piece's clamp gives as well); on a
            // given piece, strictly inside it (where piece_of finds it)
            let inside = if ON {
                (a > pc.k0) & (b > pc.k0) & (a < pc.k1) & (b < pc.k1)
            } else {
                (a >= pc.k0) & (b >= pc.k0) & (a <= pc.k1) & (b <= pc.k1)
            };
            let one = (len[k] > 0.0) & (len[k] < f64::INFINITY) & inside;
            let (x, cx) = pc.at(a);
            let (y, cy) = pc.at(b);
            let good = one & (x > 0.0) & (y > 0.0);
            ok[k] = good;
            if good {
                (ba[k], bb[k], ca[k], cb[k]) = (x, y, cx, cy);
                lu[k] = len[k] * self.inv_u;
            }
        }
        let (mut ln_a, mut ln_b) = ([0.0f64; N], [0.0f64; N]);
        for k in 0..N {
            ln_a[k] = ln_pos(ba[k]);
            ln_b[k] = ln_pos(bb[k]);
        }
        let mut t_end = [0.0f64; N];
        let mut mean_t = [0.0f64; N];
        for k in 0..N {
            let (a, b, la, lb) = (ba[k], bb[k], ln_a[k], ln_b[k]);
            // mean of ln β (mean_ln_of without its branches: both forms, one kept)
            let (lo, hi) = (a.min(b), a.max(b));
            let (l_lo, l_hi) = if a < b { (la, lb) } else { (lb, la) };
            let r = (hi - lo) / (hi + lo);
            let r2 = r * r;
            let series = 0.5 * (la + lb) + r2 * (1.0 / 3.0 + r2 * (1.0 / 5.0 + r2 * (1.0 / 7.0 + r2 / 9.0)));
            let d = hi - lo;
            let formula = (hi * l_hi - lo * l_lo) / (if d > 0.0 { d } else { 1.0 }) - 1.0;
            let mean_ln = if r < 1e-2 { series } else { formula };
            let tau = -lu[k] * mean_ln;
            let t = exp_neg(tau);
            t_end[k] = t;
            // thin_mean's test and sum, without its early return
            ok[k] &= is_thin(lu[k], a, b, la, lb);
            mean_t[k] = thin_sum(lu[k], a, b, la, lb, t);
        }
        let mut rgb = [[0.0f64; 3]; N];
        let mut alpha = [0.0f64; N];
        for k in 0..N {
            for c in 0..3 {
                rgb[k][c] = ca[k][c] - cb[k][c] * t_end[k] + (cb[k][c] - ca[k][c]) * mean_t[k];
            }
            alpha[k] = 1.0 - t_end[k];
        }
        (rgb, alpha, ok)
    }

    /// [`Self::segment`] for the segments [`Self::thin_lanes`] leaves.
    pub(crate) fn general(&self, v0: f64, v1: f64, len: f64) -> ([f64; 3], f64) {
        if !(len > 0.0) {
            return ([0.0; 3], 0.0);
        }
        let mut out = Acc { c: [0.0; 3], t: 1.0 };
        if v0 == v1 {
            let (b, c) = self.on_piece(self.piece_of(v0), v0);
            out.add(piece(len * self.inv_u, b, b, c, c));
            return out.result();
        }
        let (p0, p1) = (self.piece_of(v0), self.piece_of(v1));
        let (k0, k1) = (self.knots[p0], self.knots[p0 + 1]);
        if p0 == p1 && v0 >= k0 && v1 >= k0 && v0 <= k1 && v1 <= k1 {
            // no knot inside the segment (the common case): one piece
            let (ba, ca) = self.on_piece(p0, v0);
            let (bb, cb) = self.on_piece(p0, v1);
            out.add(piece(len * self.inv_u, ba, bb, ca, cb));
            return out.result();
        }
        // knots strictly between v0 and v1, in the order the ray meets them
        let (a, b) = if v0 < v1 { (v0, v1) } else { (v1, v0) };
        let last = self.knots.len() - 1;
        // first knot above a, first knot at or above b
        let i0 = if a < self.knots[0] {
            0
        } else if a >= self.knots[last] {
            last + 1
        } else {
            self.piece_of(a) + 1
        };
        let i1 = if b > self.knots[last] {
            last + 1
        } else {
            let p = self.piece_of(b);
            if self.knots[p] < b { p + 1 } else { p }
        };
        let inv = 1.0 / (v1 - v0);
        let mut s_prev = 0.0f64;
        let mut v_prev = v0;
        let n = i1.saturating_sub(i0);
        for step in 0..=n {
            let (s, v) = if step == n {
                (1.0, v1)
            } else {
                let k = if v0 < v1 { self.knots[i0 + step] } else { self.knots[i1 - 1 - step] };
                ((k - v0) * inv, k)
            };
            let l = (s - s_prev) * len;
            if l > 0.0 {
                let i = self.piece_of(0.5 * (v_prev + v));
                let (ba, ca) = self.on_piece(i, v_prev);
                let (bb, cb) = self.on_piece(i, v);
                out.add(piece(l * self.inv_u, ba, bb, ca, cb));
                if out.t < OPAQUE {
                    break;
                }
            }
            s_prev = s;
            v_prev = v;
        }
        out.result()
    }
}

/// A cell's value range `[lo, hi]` widened by a few units in the last place,
/// for the rounding of values interpolated inside it (`None` for NaN or an
/// empty range).
fn widened(lo: f64, hi: f64) -> Option<(f64, f64)> {
    if !(lo <= hi) {
        return None;
    }
    let eps = 16.0 * f64::EPSILON * lo.abs().max(hi.abs());
    Some((lo - eps, hi + eps))
}

struct Acc {
    c: [f64; 3],
    t: f64,
}

impl Acc {
    #[inline(always)]
    fn add(&mut self, (c, t): ([f64; 3], f64)) {
        for k in 0..3 {
            self.c[k] += self.t * c[k];
        }
        self.t *= t;
    }
    fn result(&self) -> ([f64; 3], f64) {
        (self.c, 1.0 - self.t)
    }
}

/// Mean of `ln β` for β running linearly over `[a, b]` (either order),
/// `a, b >= 0`, given `la = ln a` and `lb = ln b`.
#[inline(always)]
fn mean_ln_of(a: f64, b: f64, la: f64, lb: f64) -> f64 {
    if a == b {
        return la;
    }
    let (lo, hi, l_lo, l_hi) = if a < b { (a, b, la, lb) } else { (b, a, lb, la) };
    if lo == 0.0 {
        return l_hi - 1.0;
    }
    let r = (hi - lo) / (hi + lo);
    if r < 1e-2 {
        // with m the midpoint and a, b = m (1 -+ r): the mean of ln is
        // (ln a + ln b) / 2 + sum r^2k / (2k + 1), free of cancellation
        let r2 = r * r;
        return 0.5 * (la + lb) + r2 * (1.0 / 3.0 + r2 * (1.0 / 5.0 + r2 * (1.0 / 7.0 + r2 / 9.0)));
    }
    (hi * l_hi - lo * l_lo) / (hi - lo) - 1.0
}

/// Mean of `ln β` for β running linearly over `[a, b]` (either order), `a, b >= 0`.
#[cfg(test)]
fn mean_ln(a: f64, b: f64) -> f64 {
    mean_ln_of(a, b, a.ln(), b.ln())
}

/// One piece of optical length `lu = ℓ / u` on which β and the colour are
/// linear: its emitted colour (for unit incoming transmittance) and its
/// transmittance.
#[inline]
fn piece(lu: f64, ba: f64, bb: f64, ca: [f64; 3], cb: [f64; 3]) -> ([f64; 3], f64) {
    let ln_a = ba.ln();
    let ln_b = if bb == ba { ln_a } else { bb.ln() };
    let depth = |f: f64| -> f64 {
        // optical depth from the piece's start to fraction f of it
        if f <= 0.0 {
            return 0.0;
        }
        let b = ba + (bb - ba) * f;
        -(f * lu) * mean_ln_of(ba, b, ln_a, b.ln())
    };
    let tau = -lu * mean_ln_of(ba, bb, ln_a, ln_b);
    let t_end = (-tau).exp();
    if ca == cb {
        return ([ca[0] * (1.0 - t_end), ca[1] * (1.0 - t_end), ca[2] * (1.0 - t_end)], t_end);
    }
    let mean_t = if tau.is_infinite() {
        0.0
    } else if let Some(m) = thin_mean(lu, ba, bb, ln_a, ln_b, t_end) {
        m
    } else {
        mean_transmittance(ba, bb, tau, &depth)
    };
    let mut c = [0.0; 3];
    for k in 0..3 {
        c[k] = ca[k] - cb[k] * t_end + (cb[k] - ca[k]) * mean_t;
    }
    (c, t_end)
}

/// `∫₀¹ T(f) df` for a thin piece by Euler–Maclaurin from its ends,
/// `(T0 + T1)/2 - ΔT'/12 + ΔT'''/720 - ΔT⁽⁵⁾/30240`, the derivatives in closed
/// form: with `k = D' = -lu ln β` (so `T' = -k T`) and `β' = b`, `k⁽ⁿ⁾ =
/// -lu (n-1)! (-1)ⁿ⁻¹ bⁿ / βⁿ`, and `T⁽ⁿ⁾ = Pₙ T`, `Pₙ₊₁ = Pₙ' - k Pₙ`.
/// `None` unless `k <= THIN_K`, `|k'| <= THIN_KP` and `|β'| <= THIN_RATIO β`
/// at both ends, where the remainder is below 5e-7 (see the tests).
#[inline(always)]
fn thin_mean(lu: f64, ba: f64, bb: f64, ln_a: f64, ln_b: f64, t_end: f64) -> Option<f64> {
    is_thin(lu, ba, bb, ln_a, ln_b).then(|| thin_sum(lu, ba, bb, ln_a, ln_b, t_end))
}

/// [`thin_mean`]'s conditions.
#[inline(always)]
fn is_thin(lu: f64, ba: f64, bb: f64, ln_a: f64, ln_b: f64) -> bool {
    let b = bb - ba;
    let (k0, k1) = (-lu * ln_a, -lu * ln_b);
    let bmin = ba.min(bb);
    k0.max(k1) <= THIN_K && lu * b.abs() <= THIN_KP * bmin && b.abs() <= THIN_RATIO * bmin
}

/// [`thin_mean`]'s sum (meaningful where [`is_thin`] holds).
#[inline(always)]
fn thin_sum(lu: f64, ba: f64, bb: f64, ln_a: f64, ln_b: f64, t_end: f64) -> f64 {
    let b = bb - ba;
    let (k0, k1) = (-lu * ln_a, -lu * ln_b);
    // P1, P3, P5 at each end, from r = β' / β there (one division for both ends)
    let inv = b / (ba * bb);
    let (a1, a3, a5) = em_terms(lu, k0, bb * inv);
    let (c1, c3, c5) = em_terms(lu, k1, ba * inv);
    0.5 * (1.0 + t_end) - (c1 * t_end - a1) * EM1 + (c3 * t_end - a3) * EM3 - (c5 * t_end - a5) * EM5
}

/// Euler–Maclaurin's weights.
const EM1: f64 = 1.0 / 12.0;
const EM3: f64 = 1.0 / 720.0;
const EM5: f64 = 1.0 / 30240.0;

/// `P1, P3, P5` of [`thin_mean`] at one end, where `k = -lu ln β` and `r = β' / β`.
#[inline(always)]
fn em_terms(lu: f64, k: f64, r: f64) -> (f64, f64, f64) {
    let (k1, k2, k3, k4) = (-lu * r, lu * r * r, -2.0 * lu * r * r * r, 6.0 * lu * r * r * r * r);
    let kk = k * k;
    let p3 = -k2 + 3.0 * k * k1 - kk * k;
    let p5 = -k4 + 10.0 * k1 * k2 + 5.0 * k * k3 - 15.0 * k * k1 * k1 - 10.0 * kk * k2 + 10.0 * kk * k * k1 - kk * kk * k;
    (-k, p3, p5)
}

/// `∫₀¹ exp(-depth(f)) df` by three-point Gauss–Legendre on sub-pieces over
/// which β changes by at most [`BETA_RATIO`] (so `ln β`'s derivatives stay
/// small) and whose optical depth is at most [`SUB_DEPTH`]: the error is then
/// below 1e-6 of the piece's colour change (see the tests).
fn mean_transmittance(ba: f64, bb: f64, tau: f64, depth: &impl Fn(f64) -> f64) -> f64 {
    let (lo, hi) = (ba.min(bb), ba.max(bb));
    let lo_eff = lo.max(hi * 1e-12);
    let nb = if hi <= lo * BETA_RATIO { 1 } else { (((hi / lo_eff).ln() / BETA_RATIO.ln()).ceil() as usize).clamp(1, 160) };
    let (b0, b1) = if ba < bb { (ba.max(lo_eff), bb) } else { (ba, bb.max(lo_eff)) };
    let q = ((b1 / b0).ln() / nb as f64).exp();
    let mut sum = 0.0;
    let (mut f_prev, mut d_prev) = (0.0f64, 0.0f64);
    let mut beta_j = b0;
    for j in 1..=nb {
        let (f, d) = if j == nb {
            (1.0, tau)
        } else {
            beta_j *= q;
            let f = ((beta_j - ba) / (bb - ba)).clamp(f_prev, 1.0);
            (f, depth(f))
        };
        let m = (((d - d_prev) / SUB_DEPTH).ceil() as usize).clamp(1, 4096);
        let h = (f - f_prev) / m as f64;
        for i in 0..m {
            let c = f_prev + (i as f64 + 0.5) * h;
            let s = GL3[0].1 * ((-depth(c - GL3[0].0 * h)).exp() + (-depth(c + GL3[0].0 * h)).exp())
                + GL3[1].1 * (-depth(c)).exp();
            sum += s * h;
        }
        if (-d).exp() < OPAQUE {
            break; // T only falls from here: the rest adds below 1e-14
        }
        f_prev = f;
        d_prev = d;
    }
    sum
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tf(opacities: Vec<(f64, f32)>) -> TransferFunction {
        TransferFunction {
            colors: vec![(0.0, [0.0, 0.2, 1.0]), (0.5, [1.0, 1.0, 0.0]), (1.0, [1.0, 0.0, 0.0])],
            opacities,
            domain: (0.0, 1.0),
        }
    }

    /// The model integrated by brute force (midpoint rule, many steps).
    fn brute(tf: &TransferFunction, u: f64, v0: f64, v1: f64, len: f64) -> ([f64; 3], f64) {
        let n = 200_000;
        let ds = len / n as f64;
        let (mut c, mut t) = ([0.0f64; 3], 1.0f64);
        for i in 0..n {
            let v = (v0 + (v1 - v0) * (i as f64 + 0.5) / n as f64).clamp(0.0, 1.0);
            let (rgb, a) = tf.eval(v);
            let kappa = -(1.0 - a as f64).ln() / u;
            let da = 1.0 - (-kappa * ds).exp();
            for k in 0..3 {
                c[k] += t * da * rgb[k] as f64;
            }
            t *= 1.0 - da;
        }
        (c, 1.0 - t)
    }

    #[test]
    fn constant_opacity_is_the_step_correction() {
        let t = tf(vec![(0.0, 0.3), (1.0, 0.3)]);
        let c = Continuous::new(&t, 0.5).unwrap();
        for len in [0.01, 0.5, 1.7, 20.0] {
            let (_, a) = c.segment(0.25, 0.25, len);
            let want = 1.0 - (1.0 - 0.3f32 as f64).powf(len / 0.5);
            assert!((a - want).abs() < 1e-14, "{len}: {a} vs {want}");
        }
    }

    /// Every segment within 1e-6 (opacity) and 2e-6 (colour) of brute force.
    fn check(cases: impl IntoIterator<Item = (f64, f64, f64)>) {
        let t = tf(vec![(0.0, 0.0), (0.3, 0.05), (0.6, 0.8), (0.7, 0.1), (1.0, 0.4)]);
        let c = Continuous::new(&t, 0.2).unwrap();
        for (v0, v1, len) in cases {
            let (rgb, a) = c.segment(v0, v1, len);
            let (brgb, ba) = brute(&t, 0.2, v0, v1, len);
            assert!((a - ba).abs() < 1e-6, "alpha {v0} {v1} {len}: {a} vs {ba}");
            for k in 0..3 {
                assert!((rgb[k] - brgb[k]).abs() < 2e-6, "rgb {v0} {v1} {len}: {rgb:?} vs {brgb:?}");
            }
        }
    }

    #[test]
    fn segments_match_brute_force() {
        // long and short, rising and falling, beyond the domain, constant
        check([(0.1, 0.9, 0.3), (0.95, 0.05, 1.0), (0.62, 0.66, 0.05), (-0.5, 1.5, 2.0), (0.4, 0.4, 0.3),
               (0.3, 0.6, 4.0), (0.2, 0.21, 0.01), (0.55, 0.552, 0.002), (0.9, 0.88, 0.03), (1.2, 1.5, 0.4),
               (1.5, 1.0, 0.4), (-0.3, -0.1, 0.5)]);
        // thin pieces where α is high (β ~ 0.2): the end-point rule's edge
        check([(0.6, 0.601, 0.05), (0.62, 0.625, 0.02), (0.605, 0.6, 0.04), (0.59, 0.6, 0.03)]);
    }

    #[test]
    fn random_segments_match_brute_force() {
        let mut x = 0x2545f4914f6cdd1du64;
        let mut rnd = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64
        };
        let cases: Vec<(f64, f64, f64)> = (0..40)
            .map(|_| {
                let v0 = rnd() * 1.2 - 0.1;
                let v1 = v0 + (rnd() - 0.5) * 0.2 * rnd();
                (v0, v1, 0.3 * rnd() * rnd())
            })
            .collect();
        check(cases);
    }

    #[test]
    fn splitting_a_segment_changes_nothing() {
        let t = tf(vec![(0.0, 0.1), (0.45, 0.9), (0.55, 0.9), (1.0, 0.0)]);
        let c = Continuous::new(&t, 0.1).unwrap();
        let (v0, v1, len) = (0.05, 0.97, 0.4);
        let (whole_c, whole_a) = c.segment(v0, v1, len);
        let f = 0.37;
        let vm = v0 + (v1 - v0) * f;
        let (c1, a1) = c.segment(v0, vm, len * f);
        let (c2, a2) = c.segment(vm, v1, len * (1.0 - f));
        let a = a1 + (1.0 - a1) * a2;
        assert!((a - whole_a).abs() < 1e-12);
        for k in 0..3 {
            assert!((c1[k] + (1.0 - a1) * c2[k] - whole_c[k]).abs() < 1e-7);
        }
    }

    #[test]
    fn full_opacity_and_steps() {
        // alpha 1 over a range absorbs everything behind its start
        let t = tf(vec![(0.0, 0.0), (0.5, 0.0), (0.5, 1.0), (1.0, 1.0)]);
        let c = Continuous::new(&t, 1.0).unwrap();
        let (rgb, a) = c.segment(0.2, 0.9, 1.0);
        assert_eq!(a, 1.0);
        let (col, _) = t.eval(0.5);
        for k in 0..3 {
            assert!((rgb[k] - col[k] as f64).abs() < 1e-6, "{rgb:?} {col:?}");
        }
        let (rgb0, a0) = c.segment(0.1, 0.4, 5.0);
        assert_eq!((rgb0, a0), ([0.0; 3], 0.0));
    }

    #[test]
    fn transparent_ranges_are_those_of_zero_opacity_only() {
        let tf = TransferFunction {
            opacities: vec![(0.0, 0.0), (0.5, 0.0), (0.6, 0.7), (0.7, 0.0), (1.2, 0.0)],
            domain: (0.0, 1.2),
            ..tf(vec![])
        };
        let c = Continuous::new(&tf, 1.0).unwrap();
        assert!(c.transparent(0.1, 0.45));
        assert!(c.transparent(-5.0, 0.3), "below the domain the first point's opacity holds");
        assert!(c.transparent(0.75, 9.0), "above it the last point's");
        assert!(!c.transparent(0.45, 0.52));
        assert!(!c.transparent(0.4, 0.8), "a range holding the band");
        assert!(!c.transparent(0.5, 0.5), "a value at the knot where opacity starts to rise");
        assert!(!c.transparent(f64::NAN, 0.1));
    }

    #[test]
    fn lanes_agree_with_one_lane_bit_for_bit() {
        let t = tf(vec![(0.0, 0.0), (0.3, 0.05), (0.6, 0.8), (0.7, 0.1), (1.0, 0.4)]);
        let c = Continuous::new(&t, 0.2).unwrap();
        let mut x = 0.77f64;
        let mut rnd = move || {
            x = (x * 7.13 + 0.37).fract();
            x
        };
        let mut fast = 0;
        for _ in 0..5000 {
            let v0 = [rnd(), rnd(), rnd() * 1.2 - 0.1, rnd()];
            let v1 = v0.map(|v| v + (rnd() - 0.5) * 0.02);
            let len = [0.01 * rnd(), 0.05 * rnd(), 0.2 * rnd(), 0.0];
            let (rgb, a, ok) = c.thin_lanes::<4>(v0, v1, len);
            for k in 0..4 {
                let (rgb1, a1, ok1) = c.thin_lanes::<1>([v0[k]], [v1[k]], [len[k]]);
                assert_eq!(ok[k], ok1[0]);
                if ok[k] {
                    fast += 1;
                    assert_eq!((rgb[k], a[k]), (rgb1[0], a1[0]));
                    assert_eq!((rgb[k], a[k]), c.segment(v0[k], v1[k], len[k]));
                }
            }
        }
        assert!(fast > 10_000, "{fast}");
    }

    #[test]
    fn lanes_on_a_given_piece_agree_with_the_lookup() {
        let t = tf(vec![(0.0, 0.0), (0.3, 0.05), (0.6, 0.8), (0.7, 0.1), (1.0, 0.4)]);
        let c = Continuous::new(&t, 0.2).unwrap();
        // its points and the colour's (0.5) cut the domain at 0.3, 0.5, 0.6, 0.7
        assert_eq!(c.piece_holding(0.31, 0.49), Some(1));
        assert_eq!(c.piece_holding(0.29, 0.31), None, "a range across a point");
        assert_eq!(c.piece_holding(0.3, 0.35), None, "a range from a point");
        assert_eq!(c.piece_holding(-0.2, -0.1), None, "below the domain");
        assert_eq!(c.piece_holding(f64::NAN, 0.4), None);
        let mut x = 0.31f64;
        let mut rnd = move || {
            x = (x * 7.13 + 0.37).fract();
            x
        };
        let (mut fast, mut left) = (0, 0);
        for _ in 0..5000 {
            // values near and beyond piece 3's ends (0.6, 0.7) too
            let v0 = [0.6 + 0.1 * rnd(), 0.6 + 0.1 * rnd(), 0.58 + 0.14 * rnd(), 0.6];
            let v1 = v0.map(|v| v + (rnd() - 0.5) * 0.01);
            let len = [0.01 * rnd(), 0.05 * rnd(), 0.02 * rnd(), 0.01];
            let (rgb, a, ok) = c.thin_lanes_on::<4>(3, v0, v1, len);
            let (rgb1, a1, ok1) = c.thin_lanes::<4>(v0, v1, len);
            for k in 0..4 {
                let strictly_inside = [v0[k], v1[k]].iter().all(|&v| v > 0.6 && v < 0.7);
                if strictly_inside {
                    assert_eq!(ok[k], ok1[k]);
                }
                if ok[k] {
                    fast += 1;
                    assert!(strictly_inside);
                    assert_eq!((rgb[k], a[k]), (rgb1[k], a1[k]));
                } else {
                    left += 1;
                }
            }
        }
        assert!(fast > 10_000 && left > 1000, "{fast} {left}");
    }

    #[test]
    fn mean_ln_series_meets_the_formula() {
        // against the midpoint rule on many sub-intervals
        for &(a, b) in &[(0.5, 0.5 + 1e-9), (0.3, 0.3061), (0.3, 0.3059), (1e-3, 1.0), (0.7, 0.2)] {
            let n = 100_000;
            let mid: f64 = (0..n).map(|i| (a + (b - a) * (i as f64 + 0.5) / n as f64).ln()).sum::<f64>() / n as f64;
            assert!((mean_ln(a, b) - mid).abs() < 1e-8, "{a} {b}: {} vs {mid}", mean_ln(a, b));
        }
        assert_eq!(mean_ln(0.0, 0.7), 0.7f64.ln() - 1.0);
    }
}

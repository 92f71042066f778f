//! Transfer functions: piecewise-linear colour and opacity over a scalar domain,
//! baked to a lookup table (DESIGN §2).
//!
//! Points are in data units.  The table has `n` entries, entry `j` at
//! `vmin + j * (vmax - vmin) / (n - 1)`, and is read with linear interpolation;
//! values outside the domain clamp to the end entries.  Opacity is given per
//! reference step of one voxel (`min(spacing)`) and corrected for the lattice
//! step: `a = 1 - (1 - a_tf) ** (dt / min(spacing))`.

use crate::error::{invalid, Result};

pub const DEFAULT_TABLE_SIZE: usize = 1024;

#[derive(Debug, Clone, PartialEq)]
pub struct TransferFunction {
    /// `(value, r, g, b)` with colours in [0, 1], sorted by value.
    pub colors: Vec<(f64, [f32; 3])>,
    /// `(value, alpha)` with alpha in [0, 1] per voxel step, sorted by value.
    pub opacities: Vec<(f64, f32)>,
    /// Scalar domain `[vmin, vmax]` spanned by the table.
    pub domain: (f64, f64),
}

fn piecewise<const N: usize>(points: &[(f64, [f32; N])], v: f64) -> [f32; N] {
    let first = points[0];
    if v <= first.0 {
        return first.1;
    }
    for w in points.windows(2) {
        let (a, b) = (w[0], w[1]);
        if v <= b.0 {
            if b.0 <= a.0 {
                return b.1;
            }
            let f = ((v - a.0) / (b.0 - a.0)) as f32;
            let mut out = [0.0f32; N];
            for c in 0..N {
                out[c] = a.1[c] * (1.0 - f) + b.1[c] * f;
            }
            return out;
        }
    }
    points[points.len() - 1].1
}

impl TransferFunction {
    pub fn validate(&self) -> Result<()> {
        let (lo, hi) = self.domain;
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return invalid(format!("transfer function domain must be finite with vmin < vmax, got ({lo}, {hi})"));
        }
        if self.colors.is_empty() || self.opacities.is_empty() {
            return invalid("transfer function needs at least one colour point and one opacity point");
        }
        let mut prev = f64::NEG_INFINITY;
        for &(v, c) in &self.colors {
            if !v.is_finite() || v < prev {
                return invalid(format!("colour point values must be finite and sorted, got {v} after {prev}"));
            }
            if c.iter().any(|x| !(0.0..=1.0).contains(x)) {
                return invalid(format!("colour at value {v} must lie in [0, 1], got {c:?}"));
            }
            prev = v;
        }
        prev = f64::NEG_INFINITY;
        for &(v, a) in &self.opacities {
            if !v.is_finite() || v < prev {
                return invalid(format!("opacity point values must be finite and sorted, got {v} after {prev}"));
            }
            if !(0.0..=1.0).contains(&a) {
                return invalid(format!("opacity at value {v} must lie in [0, 1], got {a}"));
            }
            prev = v;
        }
        Ok(())
    }

    /// Unbaked colour and opacity (per voxel step) at a value.
    pub fn eval(&self, v: f64) -> ([f32; 3], f32) {
        let c = piecewise(&self.colors, v);
        let a: Vec<(f64, [f32; 1])> = self.opacities.iter().map(|&(x, a)| (x, [a])).collect();
        (c, piecewise(&a, v)[0])
    }

    /// Bake to `n` entries with opacity corrected for a step of `step_ratio`
    /// reference steps (`dt / min(spacing)`).
    pub fn bake(&self, n: usize, step_ratio: f64) -> Result<Table> {
        self.validate()?;
        if n < 2 {
            return invalid(format!("transfer table needs at least 2 entries, got {n}"));
        }
        if !(step_ratio > 0.0 && step_ratio.is_finite()) {
            return invalid(format!("step must be positive, got {step_ratio}"));
        }
        let (lo, hi) = self.domain;
        let op: Vec<(f64, [f32; 1])> = self.opacities.iter().map(|&(x, a)| (x, [a])).collect();
        let mut rgba = Vec::with_capacity(n);
        let mut raw_rgb = Vec::with_capacity(n);
        for j in 0..n {
            let v = lo + (hi - lo) * (j as f64 / (n - 1) as f64);
            let c = piecewise(&self.colors, v);
            let a_tf = piecewise(&op, v)[0] as f64;
            let a = if a_tf >= 1.0 { 1.0 } else { 1.0 - (1.0 - a_tf).powf(step_ratio) };
            rgba.push([c[0], c[1], c[2], a as f32]);
            raw_rgb.push(c);
        }
        Ok(Table::from_entries(rgba, raw_rgb, lo, hi))
    }
}

/// A baked table.  `rgba` holds straight (not premultiplied) colour and the
/// step-corrected opacity; `rgb` the colour alone (used by the projections).
#[derive(Debug, Clone)]
pub struct Table {
    pub rgba: Vec<[f32; 4]>,
    pub rgb: Vec<[f32; 3]>,
    pub lo: f64,
    pub hi: f64,
    scale: f32,
    lo32: f32,
    last: f32,
    /// The opacity column alone: the hot path reads it first.
    alpha: Vec<f32>,
    /// `nonzero[j]` = number of entries `< j` with non-zero opacity (prefix count).
    nonzero: Vec<u32>,
    /// Up to four closed value intervals outside which the opacity is exactly
    /// zero (padding intervals are empty); `None` when there are more.
    ranges: Option<[[f32; 2]; 4]>,
}

/// The value intervals of [`Table::opaque_ranges`].  A run of entries
/// `j0..=j1` with opacity gives non-zero opacity only at table coordinates in
/// `(j0 - 1, j1 + 1)`; the interval is widened by one more entry each side (so
/// the f32 rounding of value -> coordinate cannot step outside it), and made
/// unbounded where the run reaches an end of the table (values beyond the
/// domain clamp to the end entry).
fn opaque_ranges(alpha: &[f32], lo: f64, hi: f64) -> Option<[[f32; 2]; 4]> {
    let n = alpha.len();
    let width = (hi - lo) / (n - 1) as f64;
    let mut out = [[f32::INFINITY, f32::NEG_INFINITY]; 4];
    let mut count = 0;
    let mut j = 0;
    while j < n {
        if alpha[j] <= 0.0 {
            j += 1;
            continue;
        }
        let j0 = j;
        while j + 1 < n && alpha[j + 1] > 0.0 {
            j += 1;
        }
        let j1 = j;
        if count == out.len() {
            return None;
        }
        let a = if j0 == 0 { f32::NEG_INFINITY } else { (lo + (j0 as f64 - 2.0) * width) as f32 };
        let b = if j1 == n - 1 { f32::INFINITY } else { (lo + (j1 as f64 + 2.0) * width) as f32 };
        out[count] = [a, b];
        count += 1;
        j += 1;
    }
    Some(out)
}

impl Table {
    pub fn from_entries(rgba: Vec<[f32; 4]>, rgb: Vec<[f32; 3]>, lo: f64, hi: f64) -> Self {
        let n = rgba.len();
        let mut nonzero = Vec::with_capacity(n + 1);
        let mut count = 0u32;
        nonzero.push(0);
        for e in &rgba {
            count += (e[3] > 0.0) as u32;
            nonzero.push(count);
        }
        let alpha: Vec<f32> = rgba.iter().map(|e| e[3]).collect();
        let ranges = opaque_ranges(&alpha, lo, hi);
        Table {
            ranges,
            scale: ((n - 1) as f64 / (hi - lo)) as f32,
            lo32: lo as f32,
            last: (n - 1) as f32,
            alpha,
            rgba,
            rgb,
            lo,
            hi,
            nonzero,
        }
    }

    pub fn len(&self) -> usize {
        self.rgba.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rgba.is_empty()
    }

    /// Continuous table coordinate of a (non-NaN) value, clamped to `[0, n-1]`:
    /// entry index `i <= n - 2` and fraction.
    #[inline(always)]
    pub fn coord(&self, v: f32) -> (usize, f32) {
        let x = ((v - self.lo32) * self.scale).max(0.0).min(self.last);
        // SAFETY: x is finite and in [0, n-1] after the clamp (v is not NaN).
        let i = unsafe { x.to_int_unchecked::<i32>() }.min(self.rgba.len() as i32 - 2) as usize;
        (i, x - i as f32)
    }

    /// `(lo, scale, last, alpha column)`: what [`Self::coord`] and
    /// [`Self::alpha_at`] use, for a vectorised copy of the two.
    pub(crate) fn simd_parts(&self) -> (f32, f32, f32, &[f32]) {
        (self.lo32, self.scale, self.last, &self.alpha)
    }

    /// Closed value intervals (at most four, padded with empty ones) outside
    /// which [`Self::coord`] + [`Self::alpha_at`] give exactly zero; `None` when
    /// the opacity has more separate runs than that.
    pub fn opaque_ranges(&self) -> Option<&[[f32; 2]; 4]> {
        self.ranges.as_ref()
    }

    /// Step-corrected opacity at a table coordinate.
    #[inline(always)]
    pub fn alpha_at(&self, (i, f): (usize, f32)) -> f32 {
        // SAFETY: coord() returns i <= n - 2.
        let (a, b) = unsafe { (*self.alpha.get_unchecked(i), *self.alpha.get_unchecked(i + 1)) };
        a * (1.0 - f) + b * f
    }

    /// Straight colour at a table coordinate.
    #[inline(always)]
    pub fn rgb_at(&self, (i, f): (usize, f32)) -> [f32; 3] {
        // SAFETY: coord() returns i <= n - 2.
        let (a, b) = unsafe { (self.rgba.get_unchecked(i), self.rgba.get_unchecked(i + 1)) };
        let g = 1.0 - f;
        [a[0] * g + b[0] * f, a[1] * g + b[1] * f, a[2] * g + b[2] * f]
    }

    /// Straight colour and step-corrected opacity at a table coordinate: the
    /// values of [`Self::rgb_at`] and [`Self::alpha_at`] bit for bit, in one
    /// four-lane interpolation.
    #[inline(always)]
    pub fn rgba_at(&self, (i, f): (usize, f32)) -> [f32; 4] {
        // SAFETY: coord() returns i <= n - 2.
        let (a, b) = unsafe { (self.rgba.get_unchecked(i), self.rgba.get_unchecked(i + 1)) };
        let g = 1.0 - f;
        [a[0] * g + b[0] * f, a[1] * g + b[1] * f, a[2] * g + b[2] * f, a[3] * g + b[3] * f]
    }

    /// Colour and step-corrected opacity at `v`, linearly interpolated.
    #[inline(always)]
    pub fn lookup(&self, v: f32) -> [f32; 4] {
        let c = self.coord(v);
        let rgb = self.rgb_at(c);
        [rgb[0], rgb[1], rgb[2], self.alpha_at(c)]
    }

    /// Colour alone at `v` (projections apply the colour map to the projected value).
    pub fn color(&self, v: f32) -> [f32; 3] {
        if v.is_nan() {
            return [0.0; 3];
        }
        let (i, f) = self.coord(v);
        let (a, b) = (self.rgb[i], self.rgb[i + 1]);
        let g = 1.0 - f;
        [a[0] * g + b[0] * f, a[1] * g + b[1] * f, a[2] * g + b[2] * f]
    }

    /// Whether every value in `[vmin, vmax]` has zero opacity.  Conservative: it
    /// looks at every entry the interpolation of any value in the range can
    /// touch, plus one neighbour on each side against rounding.
    #[inline]
    pub fn transparent_over(&self, vmin: f32, vmax: f32) -> bool {
        if !(vmin <= vmax) {
            return true; // no finite value in the cell
        }
        let n = self.rgba.len();
        let x0 = ((vmin - self.lo32) * self.scale).clamp(0.0, self.last);
        let x1 = ((vmax - self.lo32) * self.scale).clamp(0.0, self.last);
        let i0 = (x0 as usize).saturating_sub(1);
        let i1 = ((x1 as usize) + 2).min(n - 1);
        self.nonzero[i1 + 1] - self.nonzero[i0] == 0
    }

    /// `nonzero_counts()[j]`: the entries below `j` with non-zero opacity
    /// (what [`Self::transparent_over`] reads; for the GPU's copy).
    pub fn nonzero_counts(&self) -> &[u32] {
        &self.nonzero
    }

    /// A hash of the table contents, used to cache classifications.
    pub fn fingerprint(&self) -> u64 {
        let mut h: u64 = 0xcbf29ce484222325;
        let mut eat = |x: u64| {
            h ^= x;
            h = h.wrapping_mul(0x100000001b3);
        };
        eat(self.lo.to_bits());
        eat(self.hi.to_bits());
        for e in &self.rgba {
            eat(e[3].to_bits() as u64);
        }
        h
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tf() -> TransferFunction {
        TransferFunction {
            colors: vec![(0.0, [0.0, 0.0, 0.0]), (10.0, [1.0, 0.5, 0.0])],
            opacities: vec![(0.0, 0.0), (4.0, 0.0), (6.0, 0.5), (10.0, 0.0)],
            domain: (0.0, 10.0),
        }
    }

    #[test]
    fn opacity_is_corrected_for_the_step() {
        let t = tf().bake(11, 0.5).unwrap();
        let a = t.lookup(6.0)[3] as f64;
        assert!((a - (1.0 - 0.5f64.powf(0.5))).abs() < 1e-6, "{a}");
        assert_eq!(t.lookup(-3.0), t.lookup(0.0));
        assert_eq!(t.lookup(30.0), t.lookup(10.0));
    }

    #[test]
    fn classification_is_conservative() {
        let t = tf().bake(1024, 1.0).unwrap();
        assert!(t.transparent_over(0.0, 3.9));
        assert!(!t.transparent_over(0.0, 4.05));
        assert!(!t.transparent_over(5.0, 5.0));
        assert!(t.transparent_over(f32::INFINITY, f32::NEG_INFINITY));
    }

    #[test]
    fn opaque_ranges_hold_every_value_with_opacity() {
        let bands = |pts: Vec<(f64, f32)>| TransferFunction { opacities: pts, ..tf() };
        let cases = [
            (bands(vec![(0.0, 0.0), (4.0, 0.0), (6.0, 0.5), (10.0, 0.0)]), 1),
            // opaque at both ends of the domain: the intervals are unbounded there
            (bands(vec![(0.0, 0.3), (1.0, 0.0), (8.0, 0.0), (10.0, 0.7)]), 2),
            (
                bands(vec![
                    (0.0, 0.0), (1.0, 0.4), (1.5, 0.0), (2.5, 0.0), (3.0, 0.4), (3.5, 0.0), (4.5, 0.0), (5.0, 0.4),
                    (5.5, 0.0),
                ]),
                3,
            ),
            (bands(vec![(0.0, 0.0), (10.0, 0.0)]), 0),
        ];
        for (tf, runs) in cases {
            for n in [11, 256, 1024] {
                let t = tf.bake(n, 0.5).unwrap();
                let r = t.opaque_ranges().expect("at most four runs");
                assert_eq!(r.iter().filter(|r| r[0] <= r[1]).count(), runs, "{n} entries: {r:?}");
                let mut v = -3.0f32;
                while v < 13.0 {
                    if t.lookup(v)[3] > 0.0 {
                        assert!(r.iter().any(|r| v >= r[0] && v <= r[1]), "{v} has opacity outside {r:?}");
                    }
                    v += 0.001;
                }
                for v in [f32::NEG_INFINITY, f32::INFINITY] {
                    if t.lookup(v)[3] > 0.0 {
                        assert!(r.iter().any(|r| v >= r[0] && v <= r[1]), "{v} has opacity outside {r:?}");
                    }
                }
            }
        }
        let many: Vec<(f64, f32)> = (0..=20).map(|i| (i as f64 * 0.5, (i % 2) as f32 * 0.5)).collect();
        assert!(bands(many).bake(256, 0.5).unwrap().opaque_ranges().is_none());
    }

    #[test]
    fn invalid_points_are_named() {
        let mut t = tf();
        t.opacities[1].1 = 1.5;
        assert!(t.validate().unwrap_err().to_string().contains("opacity at value 4"));
        let mut t = tf();
        t.domain = (3.0, 3.0);
        assert!(t.validate().is_err());
    }
}

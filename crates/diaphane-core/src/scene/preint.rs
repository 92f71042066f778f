//! Pre-integrated transfer functions (DESIGN §6): a table indexed by the
//! (front, back) values of a lattice segment `[p_k, p_k+1]` that gives the
//! segment's premultiplied colour and opacity in the continuous model, with the
//! value taken linear along the segment.
//!
//! Entry `(i, j)` is the segment from value `v_i` to `v_j` (entry `i` at
//! `vmin + i (vmax - vmin) / (n - 1)`), `s = dt / u` reference lengths long,
//! integrated exactly in the continuous model by the mesh renderer's
//! integrator ([`crate::mesh::Continuous`]: the segment cut at the transfer
//! function's points, the optical depth in closed form, the colour from the
//! mean transmittance).  Read with bilinear interpolation; values outside the
//! domain clamp, as the 1D table does.

use rayon::prelude::*;

use super::transfer::TransferFunction;
use crate::error::{invalid, Result};
use crate::mesh::Continuous;

/// Entries per axis of the pre-integrated table (256² × 16 bytes = 1 MiB;
/// 1024 entries gave the same PSNR to 0.02 dB on the head CT of
/// benches/bench_preint.py).
pub const PREINT_SIZE: usize = 256;

/// A segment is cut into pieces where the field bends away from the chord by
/// more than this many table entries (see [`pieces`]).
pub const BEND_ENTRIES: f32 = 2.0;
/// The most pieces a segment is cut into.
pub const MAX_PIECES: u32 = 8;

/// The pieces a segment is cut into, from `bend` in table entries: the larger
/// of the two gaps between the chord's rise and each end's tangent (the
/// trilinear field's derivative along the ray times the segment's length),
/// one piece per [`BEND_ENTRIES`], at most [`MAX_PIECES`].  The table assumes
/// the value linear along a segment; where the field curves (a thin plate of
/// bone between two samples of air, the side of a ring) the chord cuts the
/// curve and the segment gets too little opacity, always in the same
/// direction.  A linear stretch has tangents equal to the chord: one piece.
#[inline(always)]
pub fn pieces(bend: f32) -> u32 {
    let d = bend / BEND_ENTRIES;
    if d.is_nan() || d <= 1.0 {
        1
    } else {
        (d.ceil() as u32).min(MAX_PIECES)
    }
}

/// Ghost planes a brick needs on each side (low, high) when pre-integrating
/// with lattice step `step` (in reference lengths): the back sample of a
/// segment owned by the brick lies up to `step` voxels outside it and is read
/// from real voxels, so `⌈step⌉ + 1` planes on both sides (DESIGN §6), and at
/// least the shading ghosts when shading.
pub fn ghost_layers(step: f64, shading: bool) -> (usize, usize) {
    let g = step.ceil().max(0.0) as usize + 1;
    let (slo, shi) = crate::grid::volume::ghost_layers(shading);
    (g.max(slo), g.max(shi))
}

/// A baked pre-integrated table: premultiplied `[r, g, b, α]` per (front, back).
#[derive(Debug, Clone)]
pub struct PreTable {
    n: usize,
    lo32: f32,
    scale: f32,
    last: f32,
    /// Row-major: entry `(front i, back j)` at `i * n + j`.
    rgba: Vec<[f32; 4]>,
}

impl PreTable {
    /// Bake `tf` for segments of `step_ratio` reference lengths (`dt / u`):
    /// every entry is the segment integrated exactly in the continuous model
    /// ([`Continuous::segment`], the integrator of the mesh renderer).
    pub fn build(tf: &TransferFunction, n: usize, step_ratio: f64) -> Result<PreTable> {
        tf.validate()?;
        if n < 2 {
            return invalid(format!("pre-integrated table needs at least 2 entries, got {n}"));
        }
        if !(step_ratio > 0.0 && step_ratio.is_finite()) {
            return invalid(format!("step must be positive, got {step_ratio}"));
        }
        let (lo, hi) = tf.domain;
        let cont = Continuous::new(tf, 1.0)?;
        let value = |i: usize| lo + (hi - lo) * (i as f64 / (n - 1) as f64);
        let mut rgba = vec![[0.0f32; 4]; n * n];
        rgba.par_chunks_mut(n).enumerate().for_each(|(i, row)| {
            let vf = value(i);
            for (j, e) in row.iter_mut().enumerate() {
                let (c, a) = cont.segment(vf, value(j), step_ratio);
                *e = [c[0] as f32, c[1] as f32, c[2] as f32, a as f32];
            }
        });
        Ok(PreTable { n, lo32: lo as f32, scale: ((n - 1) as f64 / (hi - lo)) as f32, last: (n - 1) as f32, rgba })
    }

    /// The pieces a segment is cut into when its value departs from the
    /// chord by `bend` (data units, see [`pieces`]).
    #[inline(always)]
    pub fn pieces(&self, bend: f32) -> u32 {
        pieces(bend * self.scale)
    }

    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The value of entry 0 and the entries per data unit (float32, as
    /// [`Self::lookup`] uses them; for the GPU's copy).
    pub fn axis(&self) -> (f32, f32) {
        (self.lo32, self.scale)
    }

    /// The entries, row-major: `(front i, back j)` at `i * len() + j`.
    pub fn entries(&self) -> &[[f32; 4]] {
        &self.rgba
    }

    #[inline(always)]
    fn coord(&self, v: f32) -> (usize, f32) {
        let x = ((v - self.lo32) * self.scale).max(0.0).min(self.last);
        let i = (x as usize).min(self.n - 2);
        (i, x - i as f32)
    }

    /// Premultiplied colour and opacity of the segment from value `front` to
    /// value `back` (neither NaN), bilinearly interpolated.
    #[inline(always)]
    pub fn lookup(&self, front: f32, back: f32) -> [f32; 4] {
        let ((i, fi), (j, fj)) = (self.coord(front), self.coord(back));
        let n = self.n;
        let row = |r: usize| {
            let (a, b) = (&self.rgba[r * n + j], &self.rgba[r * n + j + 1]);
            [0, 1, 2, 3].map(|c| a[c] * (1.0 - fj) + b[c] * fj)
        };
        let (a, b) = (row(i), row(i + 1));
        [0, 1, 2, 3].map(|c| a[c] * (1.0 - fi) + b[c] * fi)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tf(opacity: f32) -> TransferFunction {
        TransferFunction {
            colors: vec![(0.0, [1.0, 0.5, 0.0]), (1.0, [0.0, 0.5, 1.0])],
            opacities: vec![(0.0, opacity), (1.0, opacity)],
            domain: (0.0, 1.0),
        }
    }

    #[test]
    fn constant_segments_are_the_point_samples() {
        // a constant value: the per-step correction 1 - (1 - a)^s exactly
        let t = PreTable::build(&tf(0.3), 64, 0.5).unwrap();
        let v = 20.0 / 63.0;
        let e = t.lookup(v, v);
        let a = 1.0 - 0.7f64.powf(0.5);
        assert!((e[3] as f64 - a).abs() < 1e-6, "{e:?} {a}");
        let (c, _) = tf(0.3).eval(v as f64);
        assert!((e[0] - c[0] * e[3]).abs() < 1e-5 && (e[2] - c[2] * e[3]).abs() < 1e-5, "{e:?}");
    }

    #[test]
    fn a_segment_is_the_continuous_model() {
        // constant opacity, colour ramp: T(s) = (1 - a)^s, the colour integral in closed form
        let (a, s) = (0.4f64, 1.5f64);
        let t = PreTable::build(&tf(a as f32), 256, s).unwrap();
        let e = t.lookup(0.0, 1.0);
        assert!((e[3] as f64 - (1.0 - (1.0 - a).powf(s))).abs() < 1e-6);
        // red runs 1 -> 0 along the segment: ∫0^s (1 - x/s) k e^(-kx) dx, k = -ln(1-a)
        let k = -(1.0 - a).ln();
        let red = (1.0 - (-k * s).exp()) - (1.0 - (1.0 + k * s) * (-k * s).exp()) / (k * s);
        assert!((e[0] as f64 - red).abs() < 1e-5, "{} {red}", e[0]);
        // front and back swapped: red now rises, so less of it survives the absorption in front
        assert!(t.lookup(1.0, 0.0)[0] < e[0]);
    }

    #[test]
    fn a_segment_is_cut_where_the_field_bends() {
        assert_eq!(pieces(0.0), 1);
        assert_eq!(pieces(BEND_ENTRIES), 1);
        assert_eq!(pieces(BEND_ENTRIES * 1.01), 2);
        assert_eq!(pieces(BEND_ENTRIES * 3.0), 3);
        assert_eq!(pieces(1e9), MAX_PIECES);
        assert_eq!(pieces(f32::NAN), 1);
        assert_eq!(pieces(f32::INFINITY), MAX_PIECES);
        // in data units through the table's scale (entries per unit)
        let t = PreTable::build(&tf(0.3), 256, 1.0).unwrap();
        assert_eq!(t.pieces(2.9 * BEND_ENTRIES / 255.0), 3);
    }

    #[test]
    fn ghosts_cover_the_back_sample() {
        assert_eq!(ghost_layers(0.5, false), (2, 2));
        assert_eq!(ghost_layers(1.0, true), (2, 2));
        assert_eq!(ghost_layers(2.5, true), (4, 4));
    }
}

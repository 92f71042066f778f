//! Label volumes: integer labels classified by their nearest voxel.
//!
//! A sample at lattice point p takes the label of the voxel nearest to p
//! (rounding each coordinate; ties go up) and that label's colour and opacity
//! per voxel step, corrected for the step like a transfer function's.  Labels
//! beyond the table, and label 0 unless it is given a colour, are transparent.
//! The sample stays where the lattice puts it and is owned by position like
//! any other, so a split label volume composites to the image of the whole; the
//! nearest voxel of an owned point is at most one plane above the owned box,
//! which the trilinear ghost layer stores.
//!
//! Optional boundary shading: the normal is the central-difference gradient
//! of the label's indicator (1 where the voxel has the sample's label, 0
//! elsewhere) at the nearest voxel, one-sided at the domain's faces only (the
//! shading ghost layers store the neighbours at brick faces), and the headlight
//! Blinn–Phong of the scalar path is applied; inside a region of one label the
//! gradient is zero and the colour is left as it is.

use crate::error::{invalid, Result};
use crate::grid::volume::{StridedView, Voxel};
use crate::scene::shading::Shading;

use super::channels::Channel;
use super::Loc;

/// Labels up to this value may be given a colour.
pub const MAX_LABEL: u32 = 65535;

/// Colour and step-corrected opacity per label value.
pub fn label_table(colors: &[(u32, [f32; 4])], step_ratio: f64) -> Result<Vec<[f32; 4]>> {
    let n = colors.iter().map(|c| c.0 as usize + 1).max().unwrap_or(0);
    let mut out = vec![[0.0f32; 4]; n];
    for &(label, [r, g, b, a]) in colors {
        if label > MAX_LABEL {
            return invalid(format!("label {label} is beyond the largest label {MAX_LABEL}"));
        }
        if ![r, g, b, a].iter().all(|v| (0.0..=1.0).contains(v)) {
            return invalid(format!("label {label}: colour and opacity must lie in [0, 1], got {:?}", [r, g, b, a]));
        }
        let corrected = 1.0 - (1.0 - a as f64).powf(step_ratio);
        out[label as usize] = [r, g, b, corrected as f32];
    }
    Ok(out)
}

/// A label channel of one brick.
pub(super) struct LabelChannel<'a, T> {
    pub(super) data: StridedView<'a, T>,
    pub(super) table: &'a [[f32; 4]],
    pub(super) shading: Option<Shading>,
    /// Global index of the stored box's low corner, and the domain's size.
    pub(super) stored_lo: [i64; 3],
    pub(super) dims: [i64; 3],
    /// `1 / (2 spacing)` per axis: central differences in world units.
    pub(super) grad_scale: [f32; 3],
}

impl<T: Voxel> LabelChannel<'_, T> {
    #[inline]
    fn label_at(&self, n: [usize; 3]) -> u32 {
        let v = self.data.at(n[0], n[1], n[2]);
        if v >= 0.0 { v as u32 } else { u32::MAX }
    }

    /// Gradient of the indicator of `label` at stored voxel `n` (global `g`).
    fn boundary_normal(&self, n: [usize; 3], g: [i64; 3], label: u32) -> [f32; 3] {
        let inside = |m: [usize; 3]| if self.label_at(m) == label { 1.0f32 } else { 0.0 };
        let mut out = [0.0f32; 3];
        for a in 0..3 {
            let (mut lo, mut hi) = (n, n);
            let mut scale = self.grad_scale[a];
            if g[a] > 0 {
                lo[a] -= 1;
            } else {
                scale *= 2.0;
            }
            if g[a] < self.dims[a] - 1 {
                hi[a] += 1;
            } else {
                scale *= 2.0;
            }
            out[a] = (inside(hi) - inside(lo)) * scale;
        }
        out
    }
}

impl<T: Voxel> Channel for LabelChannel<'_, T> {
    #[inline]
    fn sample(&self, loc: &Loc, g: [i64; 3], light: [f32; 3]) -> Option<([f32; 3], f32)> {
        let n = [0, 1, 2].map(|a| loc.l[a] + (loc.f[a] >= 0.5) as usize);
        let label = self.label_at(n);
        let [r, gr, b, a] = *self.table.get(label as usize)?;
        if a <= 0.0 {
            return None;
        }
        let mut c = [r, gr, b];
        if let Some(sh) = &self.shading {
            let gn = [0, 1, 2].map(|k| g[k] + (n[k] - loc.l[k]) as i64);
            debug_assert!((0..3).all(|k| gn[k] - self.stored_lo[k] == n[k] as i64));
            sh.apply(&mut c, self.boundary_normal(n, gn, label), light);
        }
        Some((c, a))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn label_table_corrects_opacity_and_leaves_others_transparent() {
        let t = label_table(&[(1, [1.0, 0.0, 0.0, 0.5]), (3, [0.0, 1.0, 0.0, 1.0])], 0.5).unwrap();
        assert_eq!(t.len(), 4);
        assert_eq!(t[0][3], 0.0);
        assert_eq!(t[2][3], 0.0);
        assert!((t[1][3] - (1.0 - 0.5f32.sqrt())).abs() < 1e-6);
        assert_eq!(t[3][3], 1.0);
        assert!(label_table(&[(1, [1.5, 0.0, 0.0, 0.5])], 1.0).is_err());
    }
}

//! The last steps of a frame: the projections' colour map (applied once, after
//! the last composite), the background, and 8-bit quantisation.

use crate::scene::methods::Method;
use crate::scene::transfer::Table;

/// Apply a projection's colour map to its final value image.  Returns
/// premultiplied RGBA (alpha 1 where a ray took a sample, 0 elsewhere) and the
/// projected value (the mean for `average`; NaN where no sample was taken).
pub fn finish_projection(method: Method, value: &[f32], count: &[u32], table: &Table) -> (Vec<f32>, Vec<f32>) {
    let mut rgba = vec![0.0f32; value.len() * 4];
    let mut scalar = vec![f32::NAN; value.len()];
    for i in 0..value.len() {
        if count[i] == 0 {
            continue;
        }
        let v = match method {
            Method::Average => value[i] / count[i] as f32,
            _ => value[i],
        };
        scalar[i] = v;
        let c = table.color(v);
        rgba[i * 4..i * 4 + 4].copy_from_slice(&[c[0], c[1], c[2], 1.0]);
    }
    (rgba, scalar)
}

/// Put premultiplied RGBA over an opaque background and quantise to 8-bit RGB
/// (round to nearest, clamped).
pub fn to_rgb8(rgba: &[f32], background: [f32; 3]) -> Vec<u8> {
    let mut out = Vec::with_capacity(rgba.len() / 4 * 3);
    for p in rgba.chunks_exact(4) {
        let t = 1.0 - p[3];
        for c in 0..3 {
            out.push(quantise(p[c] + t * background[c]));
        }
    }
    out
}

/// Premultiplied RGBA to straight-alpha 8-bit RGBA (for transparent PNGs).
pub fn to_rgba8(rgba: &[f32]) -> Vec<u8> {
    let mut out = Vec::with_capacity(rgba.len());
    for p in rgba.chunks_exact(4) {
        let a = p[3];
        for c in 0..3 {
            out.push(if a > 0.0 { quantise(p[c] / a) } else { 0 });
        }
        out.push(quantise(a));
    }
    out
}

#[inline]
fn quantise(v: f32) -> u8 {
    if v.is_nan() {
        return 0;
    }
    (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantise_rounds_and_clamps() {
        assert_eq!(to_rgb8(&[0.5, 2.0, -1.0, 1.0], [0.0; 3]), vec![128, 255, 0]);
        assert_eq!(to_rgb8(&[0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0]), vec![255, 0, 0]);
    }
}

//! Jittered ray starts (DESIGN §6): with jitter on, the lattice of the ray of
//! full-image pixel `(px, py)` is shifted forward by `offset(px, py) · dt`, a
//! fraction of a step that varies from pixel to pixel without pattern, so the
//! wood-grain rings of a fixed lattice on smooth surfaces become fine noise.
//!
//! The offset depends on the pixel alone (the same on every rank, brick, tile
//! and backend: a GPU shader computes the same u32 hash), and ownership by
//! position still hands every sample of the shifted lattice to exactly one
//! brick, so a split volume composites to the image of the whole with jitter
//! on as with it off.

/// The `lowbias32` integer hash (u32 wrapping arithmetic):
/// `x ^= x >> 16; x *= 0x7feb352d; x ^= x >> 15; x *= 0x846ca68b; x ^= x >> 16`.
#[inline]
pub fn lowbias32(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^= x >> 16;
    x
}

/// The lattice offset of pixel `(px, py)` of the full image, in steps:
/// `lowbias32(py · 65536 + px) / 2^32`, in [0, 1) (exact in f64).
#[inline]
pub fn offset(px: u32, py: u32) -> f64 {
    lowbias32(py.wrapping_mul(65536).wrapping_add(px)) as f64 / 4_294_967_296.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hash_values_and_offsets() {
        // lowbias32 of 0 and 1 (the definition evaluated in Python)
        assert_eq!(lowbias32(0), 0);
        assert_eq!(lowbias32(1), 0x6889_90c0);
        let (mut lo, mut hi, mut sum) = (1.0f64, 0.0f64, 0.0f64);
        for py in 0..64 {
            for px in 0..64 {
                let j = offset(px, py);
                assert!((0.0..1.0).contains(&j));
                (lo, hi, sum) = (lo.min(j), hi.max(j), sum + j);
            }
        }
        assert!(lo < 0.01 && hi > 0.99 && (sum / 4096.0 - 0.5).abs() < 0.02, "{lo} {hi} {}", sum / 4096.0);
        assert_eq!(offset(3, 2), lowbias32(2 * 65536 + 3) as f64 / 4_294_967_296.0);
    }
}

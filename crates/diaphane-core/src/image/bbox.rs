//! The bounding rectangle of an image's non-empty pixels (alpha > 0 for
//! colour, count > 0 for the projections), as the display rank needs it for
//! every final frame: rows in parallel, each scanned from the left to its
//! first non-empty pixel and from the right to its last, so that an empty row
//! costs one pass over its alphas and a full one two short scans.

use rayon::prelude::*;

use super::Rect;

/// Rows per parallel task: a task of a few hundred kilobytes at 1024 pixels a row.
const ROWS_PER_TASK: usize = 16;

/// The bounding rectangle, in the image's own pixel coordinates (x from 0 to
/// `width`, y from 0 to the number of rows), of the pixels `i` (row-major,
/// `width` per row, `n` in all) for which `full(i)`; None when there is none.
pub fn bbox_of(width: usize, n: usize, full: impl Fn(usize) -> bool + Sync) -> Option<Rect> {
    if width == 0 || n == 0 {
        return None;
    }
    // a row's non-empty span: its first pixel from the left, its last from the right
    let row = |y: usize| -> Option<Rect> {
        let base = y * width;
        let first = (0..width).find(|&x| full(base + x))?;
        let last = (first..width).rev().find(|&x| full(base + x)).unwrap_or(first);
        Some(Rect::new(first as u32, y as u32, last as u32 + 1, y as u32 + 1))
    };
    (0..n / width)
        .into_par_iter()
        .with_min_len(ROWS_PER_TASK)
        .filter_map(row)
        .reduce_with(|a, b| a.union(&b))
}

/// [`bbox_of`] of premultiplied RGBA pixels by their alpha.
pub fn color_bbox(rgba: &[f32], width: usize) -> Option<Rect> {
    bbox_of(width, rgba.len() / 4, |i| rgba[i * 4 + 3] > 0.0)
}

/// [`bbox_of`] of a projection's hit counts.
pub fn count_bbox(count: &[u32], width: usize) -> Option<Rect> {
    bbox_of(width, count.len(), |i| count[i] > 0)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rectangle by the definition: every pixel looked at.
    fn brute(width: usize, n: usize, full: impl Fn(usize) -> bool) -> Option<Rect> {
        let mut r: Option<Rect> = None;
        for i in (0..n).filter(|&i| full(i)) {
            let (x, y) = ((i % width) as u32, (i / width) as u32);
            let p = Rect::new(x, y, x + 1, y + 1);
            r = Some(r.map_or(p, |r| r.union(&p)));
        }
        r
    }

    #[test]
    fn the_rectangle_is_that_of_the_non_empty_pixels() {
        // pseudo-random sparse images of several shapes, NaN alphas counted empty
        let mut s = 0x2545_f491_4f6c_dd1du64;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        };
        for &(w, h) in &[(1, 1), (7, 3), (64, 40), (300, 17), (5, 200)] {
            for density in [0u64, 1, 20, 500, 1000] {
                let n = w * h;
                let mut rgba = vec![0.0f32; n * 4];
                for i in 0..n {
                    let r = next() % 1000;
                    rgba[i * 4 + 3] = if r < density { 0.25 } else if r % 97 == 0 { f32::NAN } else { 0.0 };
                    rgba[i * 4] = 1.0; // colour without alpha is empty
                }
                let want = brute(w, n, |i| rgba[i * 4 + 3] > 0.0);
                assert_eq!(color_bbox(&rgba, w), want, "{w}x{h} at {density}/1000");
                let count: Vec<u32> = (0..n).map(|i| (rgba[i * 4 + 3] > 0.0) as u32 * 3).collect();
                assert_eq!(count_bbox(&count, w), want, "{w}x{h} counts at {density}/1000");
            }
        }
        assert_eq!(color_bbox(&[], 0), None);
    }
}

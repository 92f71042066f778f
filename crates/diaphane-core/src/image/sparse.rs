//! Run-length encoding of partial images: runs of empty and non-empty pixels.
//!
//! `runs` alternates empty and non-empty counts, starting with an empty run
//! (which may be 0); only the non-empty pixels are stored.  A pixel is empty
//! when its alpha is 0 (colour) or its hit count is 0 (scalar).  Compositing
//! reads the runs directly, so an empty stretch costs nothing to blend.

use crate::image::blend::{over_back_into, over_front_into};

#[derive(Debug, Clone, PartialEq, Default)]
pub struct Runs {
    pub runs: Vec<u32>,
    /// Number of non-empty pixels.
    pub full: usize,
}

/// Runs of a colour (premultiplied RGBA) buffer.
pub fn color_runs(rgba: &[f32]) -> Runs {
    runs_of(rgba.len() / 4, |i| rgba[i * 4 + 3] > 0.0)
}

/// Runs of a scalar image by its hit counts.
pub fn count_runs(count: &[u32]) -> Runs {
    runs_of(count.len(), |i| count[i] > 0)
}

fn runs_of(n: usize, full: impl Fn(usize) -> bool) -> Runs {
    let mut runs = Vec::new();
    let mut i = 0;
    let mut total = 0;
    while i < n {
        let s = i;
        while i < n && !full(i) {
            i += 1;
        }
        runs.push((i - s) as u32);
        let s = i;
        while i < n && full(i) {
            i += 1;
        }
        runs.push((i - s) as u32);
        total += i - s;
    }
    Runs { runs, full: total }
}

/// Gather the non-empty elements (`channels` per pixel) of `data` along `runs`.
pub fn pack<T: Copy>(data: &[T], channels: usize, runs: &Runs) -> Vec<T> {
    let mut out = Vec::with_capacity(runs.full * channels);
    let mut p = 0usize;
    for pair in runs.runs.chunks(2) {
        p += pair[0] as usize;
        let n = pair.get(1).copied().unwrap_or(0) as usize;
        out.extend_from_slice(&data[p * channels..(p + n) * channels]);
        p += n;
    }
    out
}

/// Scatter packed elements back into a dense buffer (empty pixels left as they are).
pub fn unpack_into<T: Copy>(packed: &[T], channels: usize, runs: &Runs, dst: &mut [T]) {
    let (mut p, mut q) = (0usize, 0usize);
    for pair in runs.runs.chunks(2) {
        p += pair[0] as usize;
        let n = pair.get(1).copied().unwrap_or(0) as usize * channels;
        dst[p * channels..p * channels + n].copy_from_slice(&packed[q..q + n]);
        p += n / channels;
        q += n;
    }
}

/// Blend packed premultiplied RGBA into a dense buffer of the same pixels with `over`.
pub fn over_packed_into(packed: &[f32], runs: &Runs, dst: &mut [f32], src_in_front: bool) {
    let (mut p, mut q) = (0usize, 0usize);
    for pair in runs.runs.chunks(2) {
        p += pair[0] as usize;
        let n = pair.get(1).copied().unwrap_or(0) as usize;
        let d = &mut dst[p * 4..(p + n) * 4];
        let s = &packed[q * 4..(q + n) * 4];
        if src_in_front {
            over_front_into(s, d);
        } else {
            over_back_into(d, s);
        }
        p += n;
        q += n;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_blend() {
        let mut px = vec![0.0f32; 10 * 4];
        for i in [2usize, 3, 7] {
            px[i * 4..i * 4 + 4].copy_from_slice(&[0.1, 0.2, 0.3, 0.5]);
        }
        let r = color_runs(&px);
        assert_eq!(r.runs, vec![2, 2, 3, 1, 2, 0]);
        assert_eq!(r.full, 3);
        let packed = pack(&px, 4, &r);
        let mut back = vec![0.0f32; 40];
        unpack_into(&packed, 4, &r, &mut back);
        assert_eq!(back, px);
        let mut dst = vec![0.0f32; 40];
        over_packed_into(&packed, &r, &mut dst, true);
        assert_eq!(dst, px);
    }
}

//! Byte shuffling: byte k of every element of an array stored together, plane
//! after plane, so that the slowly varying bytes of neighbouring floats (sign,
//! exponent, high mantissa) line up for a byte compressor (LZ4, Zstandard) on
//! the compositing wire.  `unshuffle` is its exact inverse.

use rayon::prelude::*;

use crate::error::{Error, Result};

/// Elements per parallel task of `unshuffle` (long enough to amortise the task).
const CHUNK: usize = 1 << 14;

fn check(src: &[u8], elem: usize, dst: &[u8]) -> Result<usize> {
    if elem == 0 || src.len() % elem != 0 {
        return Err(Error::InvalidArgument(format!(
            "{} bytes are not a whole number of {elem}-byte elements",
            src.len()
        )));
    }
    if dst.len() != src.len() {
        return Err(Error::Shape(format!("shuffle output of {} bytes for {} bytes of input", dst.len(), src.len())));
    }
    Ok(src.len() / elem)
}

/// `dst[b * n + i] = src[i * elem + b]` for the `n` elements of `src`.
pub fn shuffle(src: &[u8], elem: usize, dst: &mut [u8]) -> Result<()> {
    let n = check(src, elem, dst)?;
    if n == 0 {
        return Ok(());
    }
    dst.par_chunks_mut(n).enumerate().for_each(|(b, plane)| {
        for (i, out) in plane.iter_mut().enumerate() {
            *out = src[i * elem + b];
        }
    });
    Ok(())
}

/// The inverse of [`shuffle`]: `dst[i * elem + b] = src[b * n + i]`.
pub fn unshuffle(src: &[u8], elem: usize, dst: &mut [u8]) -> Result<()> {
    let n = check(src, elem, dst)?;
    if n == 0 {
        return Ok(());
    }
    dst.par_chunks_mut(CHUNK * elem).enumerate().for_each(|(c, out)| {
        let first = c * CHUNK;
        for (j, e) in out.chunks_exact_mut(elem).enumerate() {
            for (b, v) in e.iter_mut().enumerate() {
                *v = src[b * n + first + j];
            }
        }
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shuffle_puts_byte_planes_together_and_unshuffle_inverts_it() {
        let src: Vec<u8> = (0..12).collect();
        let mut sh = vec![0u8; 12];
        shuffle(&src, 4, &mut sh).unwrap();
        assert_eq!(sh, vec![0, 4, 8, 1, 5, 9, 2, 6, 10, 3, 7, 11]);
        let mut back = vec![0u8; 12];
        unshuffle(&sh, 4, &mut back).unwrap();
        assert_eq!(back, src);
    }

    #[test]
    fn round_trip_across_task_chunks_for_every_element_size() {
        for elem in [1usize, 2, 4, 8] {
            let n = CHUNK * 2 + 7;
            let src: Vec<u8> = (0..n * elem).map(|i| (i * 7919 % 251) as u8).collect();
            let mut sh = vec![0u8; src.len()];
            let mut back = vec![0u8; src.len()];
            shuffle(&src, elem, &mut sh).unwrap();
            unshuffle(&sh, elem, &mut back).unwrap();
            assert_eq!(back, src, "element size {elem}");
        }
    }

    #[test]
    fn ragged_input_is_refused() {
        let mut out = vec![0u8; 5];
        assert!(shuffle(&[0u8; 5], 4, &mut out).is_err());
        assert!(shuffle(&[0u8; 8], 4, &mut out).is_err());
    }
}

//! Compositing operators between partial images: premultiplied `over` in
//! visibility order, and max / min / sum of the projections' values.

use crate::error::{Error, Result};
use crate::scene::methods::Blend;

use super::Rect;

/// Identity value of a blend for scalar images.
pub fn identity(blend: Blend) -> f32 {
    match blend {
        Blend::Max => f32::NEG_INFINITY,
        Blend::Min => f32::INFINITY,
        Blend::Sum | Blend::Over => 0.0,
    }
}

fn check_len(len: usize, rect: Rect, channels: usize, what: &str) -> Result<()> {
    if len != rect.area() * channels {
        return Err(Error::Shape(format!(
            "{what} buffer of {len} values does not match its rectangle {:?} x {channels}",
            (rect.x0, rect.y0, rect.x1, rect.y1)
        )));
    }
    Ok(())
}

/// Rows of the overlap of two rectangles: (destination start, source start, length) in pixels.
fn overlap_rows(drect: Rect, srect: Rect) -> impl Iterator<Item = (usize, usize, usize)> {
    let ov = drect.intersect(&srect);
    let (dw, sw) = (drect.width() as usize, srect.width() as usize);
    let n = ov.width() as usize;
    (ov.y0..ov.y1).map(move |y| {
        (
            (y - drect.y0) as usize * dw + (ov.x0 - drect.x0) as usize,
            (y - srect.y0) as usize * sw + (ov.x0 - srect.x0) as usize,
            n,
        )
    })
}

/// `over` of a premultiplied RGBA rectangle into another, on their overlap.
pub fn blend_color_rect(dst: &mut [f32], drect: Rect, src: &[f32], srect: Rect, src_in_front: bool) -> Result<()> {
    check_len(dst.len(), drect, 4, "destination")?;
    check_len(src.len(), srect, 4, "source")?;
    for (d0, s0, n) in overlap_rows(drect, srect) {
        let dr = &mut dst[d0 * 4..(d0 + n) * 4];
        let sr = &src[s0 * 4..(s0 + n) * 4];
        if src_in_front {
            over_front_into(sr, dr);
        } else {
            over_back_into(dr, sr);
        }
    }
    Ok(())
}

/// Max / min / sum of a scalar rectangle into another, on their overlap.
pub fn blend_scalar_rect(
    dv: &mut [f32],
    dc: &mut [u32],
    drect: Rect,
    sv: &[f32],
    sc: &[u32],
    srect: Rect,
    blend: Blend,
) -> Result<()> {
    check_len(dv.len(), drect, 1, "destination value")?;
    check_len(dc.len(), drect, 1, "destination count")?;
    check_len(sv.len(), srect, 1, "source value")?;
    check_len(sc.len(), srect, 1, "source count")?;
    for (d0, s0, n) in overlap_rows(drect, srect) {
        scalar_into(&mut dv[d0..d0 + n], &mut dc[d0..d0 + n], &sv[s0..s0 + n], &sc[s0..s0 + n], blend);
    }
    Ok(())
}

/// `dst = front over dst` for premultiplied RGBA rows.
pub fn over_front_into(front: &[f32], dst: &mut [f32]) {
    for (d, f) in dst.chunks_exact_mut(4).zip(front.chunks_exact(4)) {
        let t = 1.0 - f[3];
        d[0] = f[0] + t * d[0];
        d[1] = f[1] + t * d[1];
        d[2] = f[2] + t * d[2];
        d[3] = f[3] + t * d[3];
    }
}

/// `dst = dst over back` for premultiplied RGBA rows.
pub fn over_back_into(dst: &mut [f32], back: &[f32]) {
    for (d, b) in dst.chunks_exact_mut(4).zip(back.chunks_exact(4)) {
        let t = 1.0 - d[3];
        d[0] += t * b[0];
        d[1] += t * b[1];
        d[2] += t * b[2];
        d[3] += t * b[3];
    }
}

/// Combine scalar rows by max, min or sum; counts add.
pub fn scalar_into(dv: &mut [f32], dc: &mut [u32], sv: &[f32], sc: &[u32], blend: Blend) {
    for i in 0..dv.len() {
        if sc[i] == 0 {
            continue;
        }
        dv[i] = if dc[i] == 0 {
            sv[i]
        } else {
            match blend {
                Blend::Max => dv[i].max(sv[i]),
                Blend::Min => dv[i].min(sv[i]),
                Blend::Sum | Blend::Over => dv[i] + sv[i],
            }
        };
        dc[i] += sc[i];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn over_is_associative_on_premultiplied_pixels() {
        let a = [0.2f32, 0.1, 0.0, 0.3];
        let b = [0.1f32, 0.4, 0.2, 0.5];
        let c = [0.3f32, 0.3, 0.3, 0.6];
        let mut ab = b;
        over_front_into(&a, &mut ab);
        let mut ab_c = c;
        over_front_into(&ab, &mut ab_c);
        let mut bc = c;
        over_front_into(&b, &mut bc);
        let mut a_bc = bc;
        over_front_into(&a, &mut a_bc);
        for i in 0..4 {
            assert!((ab_c[i] - a_bc[i]).abs() < 1e-6);
        }
    }
}

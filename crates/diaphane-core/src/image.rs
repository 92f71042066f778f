//! Partial and final images.
//!
//! A partial image covers a rectangle of the full image.  Composite renders
//! carry premultiplied RGBA float32; the projections carry a float32 value and a
//! hit count per pixel (identities: -inf for max, +inf for min, 0 for sums, with
//! count 0), and the colour map is applied once, after the last composite
//! (DESIGN §2).  `over(front, back) = front + (1 - front.alpha) * back`.

use crate::error::{Error, Result};
use crate::raycast::{Blend, Method};
use crate::transfer::Table;

/// Half-open pixel rectangle `[x0, x1) × [y0, y1)` in full-image coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Rect {
    pub x0: u32,
    pub y0: u32,
    pub x1: u32,
    pub y1: u32,
}

impl Rect {
    pub const fn new(x0: u32, y0: u32, x1: u32, y1: u32) -> Self {
        Rect { x0, y0, x1, y1 }
    }
    pub fn width(&self) -> u32 {
        self.x1.saturating_sub(self.x0)
    }
    pub fn height(&self) -> u32 {
        self.y1.saturating_sub(self.y0)
    }
    pub fn area(&self) -> usize {
        self.width() as usize * self.height() as usize
    }
    pub fn is_empty(&self) -> bool {
        self.x1 <= self.x0 || self.y1 <= self.y0
    }
    pub fn intersect(&self, o: &Rect) -> Rect {
        let r = Rect::new(self.x0.max(o.x0), self.y0.max(o.y0), self.x1.min(o.x1), self.y1.min(o.y1));
        if r.is_empty() {
            Rect::default()
        } else {
            r
        }
    }
    pub fn union(&self, o: &Rect) -> Rect {
        if self.is_empty() {
            return *o;
        }
        if o.is_empty() {
            return *self;
        }
        Rect::new(self.x0.min(o.x0), self.y0.min(o.y0), self.x1.max(o.x1), self.y1.max(o.y1))
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PartialKind {
    /// Premultiplied RGBA.
    Color,
    /// Value and hit count.
    Scalar,
}

#[derive(Debug, Clone, PartialEq)]
pub enum PartialData {
    Color(Vec<f32>),
    Scalar { value: Vec<f32>, count: Vec<u32> },
}

#[derive(Debug, Clone, PartialEq)]
pub struct PartialImage {
    pub width: u32,
    pub height: u32,
    pub rect: Rect,
    pub data: PartialData,
    /// Bounding rectangle of the non-empty pixels (alpha > 0 or count > 0).
    pub bbox: Option<Rect>,
}

/// Identity value of a blend for scalar images.
pub fn identity(blend: Blend) -> f32 {
    match blend {
        Blend::Max => f32::NEG_INFINITY,
        Blend::Min => f32::INFINITY,
        Blend::Sum | Blend::Over => 0.0,
    }
}

impl PartialImage {
    pub fn new(width: u32, height: u32, rect: Rect, kind: PartialKind) -> Self {
        let n = rect.area();
        let data = match kind {
            PartialKind::Color => PartialData::Color(vec![0.0; n * 4]),
            PartialKind::Scalar => PartialData::Scalar { value: vec![0.0; n], count: vec![0; n] },
        };
        PartialImage { width, height, rect, data, bbox: None }
    }

    /// An empty image of a method: identities everywhere.
    pub fn empty_for(width: u32, height: u32, rect: Rect, method: Method) -> Self {
        let info = method.info();
        let mut im = Self::new(width, height, rect, info.partial);
        if let PartialData::Scalar { value, .. } = &mut im.data {
            value.fill(identity(info.blend));
        }
        im
    }

    pub fn kind(&self) -> PartialKind {
        match self.data {
            PartialData::Color(_) => PartialKind::Color,
            PartialData::Scalar { .. } => PartialKind::Scalar,
        }
    }

    /// Recompute `bbox` from the pixels.
    pub fn update_bbox(&mut self) {
        let w = self.rect.width() as usize;
        let mut bb = Rect::default();
        let mut any = false;
        let rows = self.rect.height() as usize;
        for y in 0..rows {
            let (mut first, mut last) = (usize::MAX, 0usize);
            for x in 0..w {
                let i = y * w + x;
                let full = match &self.data {
                    PartialData::Color(c) => c[i * 4 + 3] > 0.0,
                    PartialData::Scalar { count, .. } => count[i] > 0,
                };
                if full {
                    first = first.min(x);
                    last = x;
                }
            }
            if first != usize::MAX {
                let row = Rect::new(
                    self.rect.x0 + first as u32,
                    self.rect.y0 + y as u32,
                    self.rect.x0 + last as u32 + 1,
                    self.rect.y0 + y as u32 + 1,
                );
                bb = if any { bb.union(&row) } else { row };
                any = true;
            }
        }
        self.bbox = any.then_some(bb);
    }

    /// Blend `src` into `self` over the overlap of their rectangles.  For `Over`,
    /// `src_in_front` says which of the two is nearer the eye.
    pub fn blend_from(&mut self, src: &PartialImage, blend: Blend, src_in_front: bool) -> Result<()> {
        if self.kind() != src.kind() || self.width != src.width || self.height != src.height {
            return Err(Error::Shape("partial images of different kinds or image sizes".into()));
        }
        match (&mut self.data, &src.data) {
            (PartialData::Color(d), PartialData::Color(s)) => {
                blend_color_rect(d, self.rect, s, src.rect, src_in_front)?
            }
            (PartialData::Scalar { value: dv, count: dc }, PartialData::Scalar { value: sv, count: sc }) => {
                blend_scalar_rect(dv, dc, self.rect, sv, sc, src.rect, blend)?
            }
            _ => unreachable!("kinds checked above"),
        }
        self.bbox = match (self.bbox, src.bbox) {
            (Some(a), Some(b)) => Some(a.union(&b.intersect(&self.rect))),
            (None, Some(b)) => Some(b.intersect(&self.rect)).filter(|r| !r.is_empty()),
            (a, None) => a,
        };
        Ok(())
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

/// Encode 8-bit RGB (3 channels) or RGBA (4 channels) rows as PNG.
pub fn encode_png(pixels: &[u8], width: u32, height: u32, channels: u8, fast: bool) -> Result<Vec<u8>> {
    let color = match channels {
        1 => png::ColorType::Grayscale,
        3 => png::ColorType::Rgb,
        4 => png::ColorType::Rgba,
        c => return Err(Error::Encode(format!("PNG needs 1, 3 or 4 channels, got {c}"))),
    };
    if pixels.len() != width as usize * height as usize * channels as usize {
        return Err(Error::Encode(format!(
            "{} bytes do not make a {width}x{height} image of {channels} channels",
            pixels.len()
        )));
    }
    let mut buf = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut buf, width, height);
        enc.set_color(color);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(if fast { png::Compression::Fast } else { png::Compression::Balanced });
        let mut w = enc.write_header().map_err(|e| Error::Encode(e.to_string()))?;
        w.write_image_data(pixels).map_err(|e| Error::Encode(e.to_string()))?;
    }
    Ok(buf)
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

    #[test]
    fn png_round_trip_header() {
        let px = vec![255u8; 4 * 3 * 3];
        let data = encode_png(&px, 4, 3, 3, true).unwrap();
        assert_eq!(&data[1..4], b"PNG");
        assert!(encode_png(&px, 5, 3, 3, true).is_err());
    }

    #[test]
    fn quantise_rounds_and_clamps() {
        assert_eq!(to_rgb8(&[0.5, 2.0, -1.0, 1.0], [0.0; 3]), vec![128, 255, 0]);
        assert_eq!(to_rgb8(&[0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0]), vec![255, 0, 0]);
    }
}

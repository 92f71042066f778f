//! Partial and final images.
//!
//! A partial image covers a rectangle of the full image.  Composite renders
//! carry premultiplied RGBA float32; the projections carry a float32 value and a
//! hit count per pixel (identities: -inf for max, +inf for min, 0 for sums, with
//! count 0), and the colour map is applied once, after the last composite
//! (DESIGN §2).  `over(front, back) = front + (1 - front.alpha) * back`.

pub mod bbox;
pub mod blend;
pub mod finish;
pub mod png;
pub mod shuffle;
pub mod sparse;

use crate::error::{Error, Result};
pub use crate::scene::methods::PartialKind;
use crate::scene::methods::{Blend, Method};

pub use blend::{blend_color_rect, blend_scalar_rect, identity, over_back_into, over_front_into, scalar_into};
pub use finish::{finish_projection, to_rgb8, to_rgba8};
pub use png::{decode_png, encode_png};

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
        let local = match &self.data {
            PartialData::Color(c) => bbox::color_bbox(c, w),
            PartialData::Scalar { count, .. } => bbox::count_bbox(count, w),
        };
        let (x, y) = (self.rect.x0, self.rect.y0);
        self.bbox = local.map(|r| Rect::new(r.x0 + x, r.y0 + y, r.x1 + x, r.y1 + y));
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


//! A frame as the cell projector sees it: the rays of the pixels of a
//! rectangle, the mesh's points in camera coordinates, and the depths each
//! pixel's ray keeps under clip planes.
//!
//! Camera coordinates are `(x, y, z)` along the image's right, up and viewing
//! directions, relative to the eye (the orthographic start plane's centre); the
//! ray of a pixel is `(X, Y)`, exactly the values [`RayFrame::ray`] scales its
//! right and up vectors by (see [`super::project`]).

use crate::image::Rect;
use crate::scene::camera::RayFrame;

use super::tetra::TetMesh;

/// The frame's rays and the mesh's points in camera coordinates.
pub(crate) struct View {
    pub ortho: bool,
    pub width: u32,
    pub height: u32,
    pub rect: Rect,
    pub half_w: f64,
    pub half_h: f64,
    /// `X` of each column of `rect`, `Y` of each row.
    pub xs: Vec<f64>,
    pub ys: Vec<f64>,
    pub cam: Vec<[f64; 3]>,
    /// With clip planes: per pixel of `rect`, the closed range of depths its
    /// ray keeps ([`Self::clip_to`]).
    pub clip: Option<Vec<(f64, f64)>>,
}

impl View {
    pub fn new(mesh: &TetMesh, frame: &RayFrame, rect: Rect) -> View {
        use rayon::prelude::*;
        let (e, r, u, f) = (frame.eye, frame.right, frame.up, frame.forward);
        let cam = mesh
            .points
            .par_iter()
            .map(|p| {
                let d = crate::geom::Vec3::from_array(*p) - e;
                [d.dot(r), d.dot(u), d.dot(f)]
            })
            .collect();
        // the same expressions as RayFrame::ray, so a pixel's ray does not
        // depend on the rectangle it is rendered in
        let xs = (rect.x0..rect.x1)
            .map(|px| (((px as f64 + 0.5) / frame.width as f64) * 2.0 - 1.0) * frame.half_w)
            .collect();
        let ys = (rect.y0..rect.y1)
            .map(|py| (1.0 - ((py as f64 + 0.5) / frame.height as f64) * 2.0) * frame.half_h)
            .collect();
        View {
            ortho: frame.orthographic,
            width: frame.width,
            height: frame.height,
            rect,
            half_w: frame.half_w,
            half_h: frame.half_h,
            xs,
            ys,
            cam,
            clip: None,
        }
    }

    /// Keep, of each pixel's ray, the depths on the non-negative side of every
    /// world-space plane `(q, n)`.  Along the ray `eye + t (X r + Y u + f)`
    /// (orthographic: `eye + X r + Y u + t f`) a plane's function
    /// `n · (p - q)` is linear in the depth `t`, so each plane keeps a closed
    /// half-line of depths and all of them an interval, computed once per
    /// pixel from the pixel and the planes alone: every cell, strip and thread
    /// clips a ray at the same depths.
    pub fn clip_to(&mut self, frame: &RayFrame, planes: &[([f64; 3], [f64; 3])]) {
        use rayon::prelude::*;
        if planes.is_empty() {
            self.clip = None;
            return;
        }
        let (e, r, u, f) = (frame.eye, frame.right, frame.up, frame.forward);
        // per plane: n · (eye - q) and n along the frame's axes
        let coef: Vec<[f64; 4]> = planes
            .iter()
            .map(|&(q, n)| {
                let n = crate::geom::Vec3::from_array(n);
                [n.dot(e - crate::geom::Vec3::from_array(q)), n.dot(r), n.dot(u), n.dot(f)]
            })
            .collect();
        let (xs, ys, ortho) = (&self.xs, &self.ys, self.ortho);
        let w = xs.len();
        self.clip = Some(
            (0..w * ys.len())
                .into_par_iter()
                .map(|i| {
                    let (x, y) = (xs[i % w], ys[i / w]);
                    let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
                    for &[c, nr, nu, nf] in &coef {
                        // n · (p - q) = c0 + t s
                        let (c0, s) = if ortho { (c + x * nr + y * nu, nf) } else { (c, x * nr + y * nu + nf) };
                        if s > 0.0 {
                            lo = lo.max(-c0 / s);
                        } else if s < 0.0 {
                            hi = hi.min(-c0 / s);
                        } else if !(c0 >= 0.0) {
                            return (f64::INFINITY, f64::NEG_INFINITY);
                        }
                    }
                    (lo, hi)
                })
                .collect(),
        );
    }

    /// Continuous pixel coordinates of a camera-space point (perspective: z > 0).
    #[inline(always)]
    pub(super) fn pixel(&self, p: [f64; 3]) -> (f64, f64) {
        let (x, y) = if self.ortho { (p[0], p[1]) } else { (p[0] / p[2], p[1] / p[2]) };
        ((x / self.half_w + 1.0) * 0.5 * self.width as f64, (1.0 - y / self.half_h) * 0.5 * self.height as f64)
    }

    /// Whether the perspective projection of `p` is safe to use for spans.
    #[inline(always)]
    pub(super) fn projectable(&self, p: [f64; 3]) -> bool {
        self.ortho || p[2] > 1e-9 * (p[0].abs() + p[1].abs()) + f64::MIN_POSITIVE
    }
}

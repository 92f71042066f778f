//! Several channels on one grid (DESIGN §6).
//!
//! Per lattice sample, each channel c gives a colour Cc and a step-corrected
//! opacity αc: a scalar channel by trilinear interpolation and its own
//! transfer function, a label channel (`labels.rs`) by its nearest voxel and
//! a colour table.  The sample's opacity is α = 1 − Π(1 − αc) and its colour
//! the opacity-weighted mean Σ αc·Cc / Σ αc; it is composited front to back
//! like any sample, so compositing and parallel rendering are unchanged.
//!
//! Every channel is a brick of the same stored box, so the lattice, the
//! ownership of samples and the cell a sample falls in come from the primary
//! brick's context; each channel reads its own voxels there (through its own
//! strides).  Empty-space skipping is off on this path: a macrocell would have
//! to be transparent for every channel at once.  With shading, each scalar
//! channel is shaded by its own gradient before the channels are combined.

use crate::error::{invalid, Error, Result};
use crate::geom::Vec3;
use crate::grid::volume::{Grid, StridedView, Voxel};
use crate::scene::shading::Shading;
use crate::scene::transfer::Table;

use super::labels::LabelChannel;
use super::sampling::{gradient_in, value_in};
use super::tiles::TileJob;
use super::{Ctx, Loc};

/// A channel as the walk sees it.
pub(crate) trait Channel: Sync {
    /// Colour and step-corrected opacity at a sample (`loc` in the stored box,
    /// `g` its global cell); `light` is the headlight direction.  `None` is
    /// fully transparent (or NaN).
    fn sample(&self, loc: &Loc, g: [i64; 3], light: [f32; 3]) -> Option<([f32; 3], f32)>;
}

/// The channels of one frame, all bricks of the primary brick's stored box.
#[derive(Default)]
pub struct Channels<'a> {
    list: Vec<Box<dyn Channel + 'a>>,
    shapes: Vec<[usize; 3]>,
}

impl<'a> Channels<'a> {
    /// A scalar channel: `data` through its baked transfer function `table`,
    /// shaded by its own gradient when `shading` is given.
    pub fn push_scalar<T: Voxel>(&mut self, data: StridedView<'a, T>, table: &'a Table, grid: &Grid,
                                 shading: Option<Shading>) {
        self.shapes.push(data.shape());
        let grad_scale = grid.spacing.map(|s| (0.5 / s) as f32);
        self.list.push(Box::new(ScalarChannel { data, table, shading, dims: grid.dims.map(|v| v as i64), grad_scale }));
    }

    /// A label channel (see `labels.rs`); `table` from [`super::labels::label_table`].
    pub fn push_labels<T: Voxel>(&mut self, data: StridedView<'a, T>, table: &'a [[f32; 4]], grid: &Grid,
                                 stored_lo: [usize; 3], shading: Option<Shading>) {
        self.shapes.push(data.shape());
        self.list.push(Box::new(LabelChannel {
            data,
            table,
            shading,
            stored_lo: stored_lo.map(|v| v as i64),
            dims: grid.dims.map(|v| v as i64),
            grad_scale: grid.spacing.map(|s| (0.5 / s) as f32),
        }));
    }

    pub fn len(&self) -> usize {
        self.list.len()
    }

    pub fn is_empty(&self) -> bool {
        self.list.is_empty()
    }

    /// Every channel must be a brick of the same stored box.
    pub(super) fn check(&self, shape: [usize; 3]) -> Result<()> {
        if self.list.is_empty() {
            return invalid("a multi-channel render needs at least one channel");
        }
        for (i, s) in self.shapes.iter().enumerate() {
            if *s != shape {
                return Err(Error::Shape(format!("channel {i} holds {s:?} voxels, the brick {shape:?}")));
            }
        }
        Ok(())
    }
}

/// A scalar channel: trilinear samples through its own transfer function table.
struct ScalarChannel<'a, T> {
    data: StridedView<'a, T>,
    table: &'a Table,
    shading: Option<Shading>,
    dims: [i64; 3],
    grad_scale: [f32; 3],
}

impl<T: Voxel> Channel for ScalarChannel<'_, T> {
    #[inline]
    fn sample(&self, loc: &Loc, g: [i64; 3], light: [f32; 3]) -> Option<([f32; 3], f32)> {
        let s = self.data.strides();
        let off = loc.l[0] as isize * s[0] + loc.l[1] as isize * s[1] + loc.l[2] as isize * s[2];
        // SAFETY: `loc` is a stored cell of the primary brick, whose stored box this
        // channel shares, so its 8 corners are stored here too.
        let v = unsafe { value_in(&self.data, s, off, loc.f) };
        if v.is_nan() {
            return None;
        }
        let x = self.table.coord(v);
        let a = self.table.alpha_at(x);
        if a <= 0.0 {
            return None;
        }
        let mut c = self.table.rgb_at(x);
        if let Some(sh) = &self.shading {
            // SAFETY: the channel's brick has the primary's stored box and ghost layers.
            let grad = unsafe { gradient_in(&self.data, s, self.dims, self.grad_scale, g, off, loc.f) };
            sh.apply(&mut c, grad, light);
        }
        Some((c, a))
    }
}

/// Combine the channels' colours and opacities at one sample (DESIGN §6):
/// (opacity-weighted mean colour, 1 − Π(1 − αc)); `None` when all are transparent.
#[inline]
pub fn combine(parts: impl Iterator<Item = ([f32; 3], f32)>) -> Option<([f32; 3], f32)> {
    let (mut num, mut den, mut keep) = ([0.0f32; 3], 0.0f32, 1.0f32);
    for (c, a) in parts {
        num[0] += a * c[0];
        num[1] += a * c[1];
        num[2] += a * c[2];
        den += a;
        keep *= 1.0 - a;
    }
    (den > 0.0).then(|| ([num[0] / den, num[1] / den, num[2] / den], 1.0 - keep))
}

impl<T: Voxel> TileJob<'_, T> {
    /// One tile of a multi-channel frame: every lattice sample of the region,
    /// combined over the channels and composited front to back.
    pub(super) fn channel_tile(&self, set: &Channels<'_>, tile: &crate::image::Rect) -> (u64, u64) {
        let (ctx, r, cull) = (self.ctx, self.rect, self.cull);
        let rw = r.width() as usize;
        let (mut samples, mut rays) = (0u64, 0u64);
        for py in tile.y0..tile.y1 {
            for px in tile.x0..tile.x1 {
                let idx = (py - r.y0) as usize * rw + (px - r.x0) as usize;
                let (mut rgb, mut alpha) = ([0.0f32; 3], 0.0f32);
                if px >= cull.x0 && px < cull.x1 && py >= cull.y0 && py < cull.y1 {
                    let (st, d) = ctx.frame.ray(px, py);
                    // jitter: as in tiles.rs, the same offset per pixel
                    let st = if self.params.jitter { st + d * (crate::scene::jitter::offset(px, py) * ctx.dt) } else { st };
                    if let Some(n) = march(ctx, set, st, d, self.threshold, &mut rgb, &mut alpha) {
                        samples += n;
                        rays += 1;
                    }
                }
                // SAFETY: idx is a pixel of this tile, written by this thread only.
                unsafe {
                    let c = self.out.color.add(idx * 4);
                    *c = rgb[0];
                    *c.add(1) = rgb[1];
                    *c.add(2) = rgb[2];
                    *c.add(3) = alpha;
                }
            }
        }
        (samples, rays)
    }
}

/// March one ray through every channel; the number of samples, or `None` when
/// no lattice point of the ray lies in the region.
fn march<T: Voxel>(
    ctx: &Ctx<'_, T>,
    set: &Channels<'_>,
    st: Vec3,
    d: Vec3,
    threshold: f32,
    rgb: &mut [f32; 3],
    alpha: &mut f32,
) -> Option<u64> {
    let r = ctx.voxel_ray(st, d);
    let (k0, k1) = ctx.kept_range(&r)?;
    let light = [-d.x as f32, -d.y as f32, -d.z as f32];
    let mut n = 0u64;
    for k in k0..=k1 {
        let loc = ctx.locate(ctx.point(&r, k));
        let g = ctx.global(loc.l);
        n += 1;
        let Some((c, a)) = combine(set.list.iter().filter_map(|ch| ch.sample(&loc, g, light))) else {
            continue;
        };
        let w = (1.0 - *alpha) * a;
        rgb[0] += w * c[0];
        rgb[1] += w * c[1];
        rgb[2] += w * c[2];
        *alpha += w;
        if *alpha >= threshold {
            break;
        }
    }
    Some(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_transparent_channel_leaves_the_other_alone() {
        let c = [0.2f32, 0.5, 0.9];
        let (got, a) = combine([(c, 0.3f32), ([1.0, 0.0, 0.0], 0.0)].into_iter()).unwrap();
        assert_eq!(a, 0.3);
        for i in 0..3 {
            assert!((got[i] - c[i]).abs() <= 1e-7);
        }
        assert!(combine([([1.0, 1.0, 1.0], 0.0f32)].into_iter()).is_none());
    }

    #[test]
    fn opacities_combine_as_independent_layers() {
        let (c, a) = combine([([1.0, 0.0, 0.0], 0.5f32), ([0.0, 0.0, 1.0], 0.5)].into_iter()).unwrap();
        assert!((a - 0.75).abs() < 1e-7);
        assert_eq!(c, [0.5, 0.0, 0.5]);
    }
}

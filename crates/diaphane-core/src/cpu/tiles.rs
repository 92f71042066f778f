//! Tiles of rays: the unit of work the rayon workers take, compiled three
//! times (baseline x86-64, AVX2, AVX-512) and chosen at run time.

use crate::geom::Vec3;
use crate::grid::volume::Voxel;
use crate::image::{PartialData, PartialImage, Rect};
use crate::scene::jitter;
use crate::scene::methods::Method;
use crate::scene::shading::Shading;
use crate::scene::transfer::Table;

use super::accumulate::{Accumulate, Average, Composite, Maximum, Minimum};
use super::{Ctx, Isa, March, Out, RenderParams};
use crate::scene::preint::PreTable;

/// Everything a tile needs; `run` renders one tile and returns (samples, rays hit).
pub(super) struct TileJob<'a, T> {
    pub(super) ctx: &'a Ctx<'a, T>,
    pub(super) params: &'a RenderParams,
    pub(super) table: &'a Table,
    pub(super) out: Out,
    pub(super) rect: Rect,
    /// Pixels outside this rectangle miss the region (see [`ray_bounds`]).
    pub(super) cull: Rect,
    /// Walk a tile's pixels column by column (tall tiles, see [`auto_tile`]).
    pub(super) col_major: bool,
    pub(super) shade: bool,
    pub(super) threshold: f32,
    pub(super) shading: Shading,
    /// The pre-integrated table when compositing segments (composite only).
    pub(super) preint: Option<&'a PreTable>,
    /// Several channels (`channels.rs`) instead of the brick's own values.
    pub(super) channels: Option<&'a super::channels::Channels<'a>>,
}

// SAFETY: Out points into disjoint pixels per tile; the rest is shared read-only.
unsafe impl<T: Sync> Sync for TileJob<'_, T> {}

impl<T: Voxel> TileJob<'_, T> {
    pub(super) fn run(&self, tile: &Rect, isa: Isa) -> (u64, u64) {
        match isa {
            Isa::Baseline => self.tile::<0>(tile),
            #[cfg(target_arch = "x86_64")]
            // SAFETY: isa() returns Avx2 only when the CPU has the features.
            Isa::Avx2 => unsafe { self.tile_avx2(tile) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: isa() returns Avx512 only when the CPU has the features.
            Isa::Avx512 => unsafe { self.tile_avx512(tile) },
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx,avx2,bmi1,bmi2,lzcnt,popcnt")]
    unsafe fn tile_avx2(&self, tile: &Rect) -> (u64, u64) {
        self.tile::<1>(tile)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx,avx2,bmi1,bmi2,lzcnt,popcnt,avx512f,avx512vl,avx512dq")]
    unsafe fn tile_avx512(&self, tile: &Rect) -> (u64, u64) {
        self.tile::<2>(tile)
    }

    /// One tile; `V`: compiled for 0 the baseline, 1 AVX2, 2 AVX-512 (see [`Ctx::step`]).
    #[inline(always)]
    fn tile<const V: u8>(&self, tile: &Rect) -> (u64, u64) {
        if let Some(set) = self.channels {
            return self.channel_tile(set, tile);
        }
        let out = self.out;
        let (shade, threshold, shading) = (self.shade, self.threshold, self.shading);
        // SAFETY (stores): every index passed to a store is a pixel of this
        // tile inside the rect, written by this thread only.
        match self.params.method {
            Method::Composite => {
                let make = |d: Vec3| Composite {
                    table: self.table,
                    shading: shade.then(|| (shading, [-d.x as f32, -d.y as f32, -d.z as f32])),
                    threshold,
                    rgb: [0.0; 3],
                    trans: 1.0,
                };
                let store = |idx: usize, acc: &Composite| unsafe {
                    let c = out.color.add(idx * 4);
                    *c = acc.rgb[0];
                    *c.add(1) = acc.rgb[1];
                    *c.add(2) = acc.rgb[2];
                    *c.add(3) = acc.alpha();
                };
                match (self.preint, shade, self.params.skipping) {
                    (None, true, _) => self.rays::<_, true, V>(tile, make, store),
                    (None, false, _) => self.rays::<_, false, V>(tile, make, store),
                    // pre-integrated segments (see super::preint)
                    (Some(pt), true, true) => self.rays_with(tile, make, store, Segments::<_, true, true, V> { ctx: self.ctx, pt }),
                    (Some(pt), true, false) => self.rays_with(tile, make, store, Segments::<_, true, false, V> { ctx: self.ctx, pt }),
                    (Some(pt), false, true) => self.rays_with(tile, make, store, Segments::<_, false, true, V> { ctx: self.ctx, pt }),
                    (Some(pt), false, false) => self.rays_with(tile, make, store, Segments::<_, false, false, V> { ctx: self.ctx, pt }),
                }
            }
            Method::Maximum => self.rays::<_, false, V>(
                tile,
                |_| Maximum { value: f32::NEG_INFINITY, count: 0 },
                |idx, acc: &Maximum| unsafe { store_scalar(out, idx, acc.value, acc.count) },
            ),
            Method::Minimum => self.rays::<_, false, V>(
                tile,
                |_| Minimum { value: f32::INFINITY, count: 0 },
                |idx, acc: &Minimum| unsafe { store_scalar(out, idx, acc.value, acc.count) },
            ),
            Method::Average => self.rays::<_, false, V>(
                tile,
                |_| Average { sum: 0.0, count: 0 },
                |idx, acc: &Average| unsafe { store_scalar(out, idx, acc.sum as f32, acc.count) },
            ),
        }
    }

    /// March the rays of a tile; `make` gives a ray's
    /// fresh accumulator from its direction, `store` writes a finished one.
    #[inline(always)]
    fn rays<A: Accumulate, const SHADE: bool, const V: u8>(
        &self,
        tile: &Rect,
        make: impl Fn(Vec3) -> A,
        store: impl Fn(usize, &A),
    ) -> (u64, u64) {
        let ctx = self.ctx;
        if self.params.skipping {
            self.rays_with(tile, make, store, Steps::<_, SHADE, true, V> { ctx })
        } else {
            self.rays_with(tile, make, store, Steps::<_, SHADE, false, V> { ctx })
        }
    }

    /// The pixel loop: `walk` marches started rays to their ends, two at a
    /// time (each ray's image is the same as alone: the rays share nothing).  (A walk is a
    /// type with an always-inlined method, not a closure: a closure's body is
    /// compiled without the tile loop's target features.)
    #[inline(always)]
    fn rays_with<A: Accumulate>(
        &self,
        tile: &Rect,
        make: impl Fn(Vec3) -> A,
        store: impl Fn(usize, &A),
        walk: impl Walk<A>,
    ) -> (u64, u64) {
        let (ctx, r, cull) = (self.ctx, self.rect, self.cull);
        let rw = r.width() as usize;
        let (mut samples, mut rays) = (0u64, 0u64);
        let mut pending: Option<(usize, March<A>)> = None;
        let col_major = self.col_major;
        let (outer, inner) =
            if col_major { (tile.x0..tile.x1, tile.y0..tile.y1) } else { (tile.y0..tile.y1, tile.x0..tile.x1) };
        for o in outer {
            for i in inner.clone() {
                let (px, py) = if col_major { (o, i) } else { (i, o) };
                let idx = (py - r.y0) as usize * rw + (px - r.x0) as usize;
                if px < cull.x0 || px >= cull.x1 || py < cull.y0 || py >= cull.y1 {
                    store(idx, &make(ctx.frame.forward));
                    continue;
                }
                let (st, d) = ctx.frame.ray(px, py);
                // jitter: the lattice starts offset(px, py) steps along the ray
                let st = if self.params.jitter { st + d * (jitter::offset(px, py) * ctx.dt) } else { st };
                match ctx.start(st, d, make(d)) {
                    // two rays marched side by side: one's loads overlap the other's work
                    Ok(mut m) => match pending.take() {
                        None => pending = Some((idx, m)),
                        Some((i0, mut m0)) => {
                            walk.walk2(&mut m0, &mut m);
                            samples += m0.samples + m.samples;
                            rays += 2;
                            store(i0, &m0.acc);
                            store(idx, &m.acc);
                        }
                    },
                    Err(acc) => store(idx, &acc),
                }
            }
        }
        if let Some((i0, mut m0)) = pending {
            walk.walk(&mut m0);
            samples += m0.samples;
            rays += 1;
            store(i0, &m0.acc);
        }
        (samples, rays)
    }
}

/// How a started ray is marched to its end.
pub(super) trait Walk<A> {
    fn walk(&self, m: &mut March<A>);

    /// Two independent rays to their ends.
    #[inline(always)]
    fn walk2(&self, a: &mut March<A>, b: &mut March<A>) {
        self.walk(a);
        self.walk(b);
    }
}

/// The lattice walk of [`Ctx::step`] (batches, skipping).
struct Steps<'c, T, const SHADE: bool, const SKIP: bool, const V: u8> {
    ctx: &'c Ctx<'c, T>,
}

impl<A: Accumulate, T: Voxel, const SHADE: bool, const SKIP: bool, const V: u8> Walk<A> for Steps<'_, T, SHADE, SKIP, V> {
    #[inline(always)]
    fn walk(&self, m: &mut March<A>) {
        while !self.ctx.step::<A, SHADE, SKIP, V>(m) {}
    }

    /// A step of each in turn while both go on, then the survivor alone.
    #[inline(always)]
    fn walk2(&self, a: &mut March<A>, b: &mut March<A>) {
        loop {
            let da = self.ctx.step::<A, SHADE, SKIP, V>(a);
            let db = self.ctx.step::<A, SHADE, SKIP, V>(b);
            match (da, db) {
                (false, false) => {}
                (true, true) => return,
                (true, false) => return self.walk(b),
                (false, true) => return self.walk(a),
            }
        }
    }
}

/// Pre-integrated segments ([`Ctx::march_preint`]).
struct Segments<'c, T, const SHADE: bool, const SKIP: bool, const V: u8> {
    ctx: &'c Ctx<'c, T>,
    pt: &'c PreTable,
}

impl<'t, T: Voxel, const SHADE: bool, const SKIP: bool, const V: u8> Walk<Composite<'t>> for Segments<'_, T, SHADE, SKIP, V> {
    #[inline(always)]
    fn walk(&self, m: &mut March<Composite<'t>>) {
        self.ctx.march_preint::<SHADE, SKIP, V>(m, self.pt)
    }

    /// A step of each in turn while both go on (one ray's loads overlap the
    /// other's segments), then the survivor alone.
    #[inline(always)]
    fn walk2(&self, a: &mut March<Composite<'t>>, b: &mut March<Composite<'t>>) {
        let (ctx, pt) = (self.ctx, self.pt);
        // None: finished (on entering the domain, or at a step)
        let (mut ra, mut rb) = (ctx.preint_start::<SHADE, V>(a, pt), ctx.preint_start::<SHADE, V>(b, pt));
        loop {
            match (ra.as_mut(), rb.as_mut()) {
                (Some(x), Some(y)) => {
                    if ctx.preint_step::<SHADE, SKIP, V>(a, pt, x) {
                        ra = None;
                    }
                    if ctx.preint_step::<SHADE, SKIP, V>(b, pt, y) {
                        rb = None;
                    }
                }
                (Some(x), None) => return ctx.preint_finish::<SHADE, SKIP, V>(a, pt, x),
                (None, Some(y)) => return ctx.preint_finish::<SHADE, SKIP, V>(b, pt, y),
                (None, None) => return,
            }
        }
    }
}

/// # Safety
/// `idx` must be a pixel of the output rectangle written by one thread only.
#[inline(always)]
unsafe fn store_scalar(out: Out, idx: usize, value: f32, count: u32) {
    *out.value.add(idx) = value;
    *out.count.add(idx) = count;
}

/// The output buffers of `image` as raw pointers for the tiles.
pub(super) fn out_ptrs(image: &mut PartialImage) -> Out {
    {
        match &mut image.data {
            PartialData::Color(c) => Out {
                color: c.as_mut_ptr(),
                value: std::ptr::null_mut(),
                count: std::ptr::null_mut(),
            },
            PartialData::Scalar { value, count } => Out {
                color: std::ptr::null_mut(),
                value: value.as_mut_ptr(),
                count: count.as_mut_ptr(),
            },
        }
    }
}


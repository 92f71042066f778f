//! The per-ray accumulators of the render methods, each with its own
//! empty-space rule (DESIGN §2): composite skips macrocells whose opacity is
//! zero over their range; maximum skips cells whose max is not above the ray's
//! current max, minimum likewise with min; average skips only cells with no
//! finite voxel.

use crate::scene::shading::Shading;
use crate::scene::transfer::Table;

/// One macrocell as seen by the walk.
#[derive(Clone, Copy)]
pub(crate) struct Cell {
    pub min: f32,
    pub max: f32,
    /// Transfer function transparent over [min, max].
    pub transparent: bool,
}

/// The per-ray accumulator of a method.
pub(crate) trait Accumulate {
    /// [`Self::skip`] looks at the cell's transparency alone (the walk may then
    /// use [`crate::grid::macrocell::Classification::climb`]).
    const SKIPS_TRANSPARENT: bool = false;
    /// May the walk skip every sample of this macrocell?
    fn skip(&self, cell: Cell) -> bool;
    /// Take one (non-NaN) sample; `gradient` yields the world-space gradient
    /// (only called when shading).  Returns true when the ray is finished.
    fn sample(&mut self, v: f32, gradient: impl FnOnce() -> [f32; 3]) -> bool;
    /// The table whose zero-opacity samples [`Self::sample`] ignores, if any:
    /// a batch may then classify its samples itself and pass the ones with
    /// opacity to [`Self::blend`].
    fn opacity_table(&self) -> Option<&Table> {
        None
    }
    /// Take a sample already classified against [`Self::opacity_table`] (its
    /// step-corrected opacity there is positive) by its table coordinate.  Only
    /// called for methods that have a table.
    fn blend(&mut self, _coord: (usize, f32), _gradient: impl FnOnce() -> [f32; 3]) -> bool {
        unreachable!("blend is only called for methods with an opacity table")
    }
    /// [`Self::blend`] with the sample's shading already reduced to its
    /// Blinn–Phong factors ([`Shading::factors`]; `None`: unshaded).
    fn blend_lit(&mut self, _coord: (usize, f32), _factors: Option<[f32; 2]>) -> bool {
        unreachable!("blend_lit is only called for methods with an opacity table")
    }
    /// The shading of a shaded render and the direction towards its light.
    fn shading(&self) -> Option<&(Shading, [f32; 3])> {
        None
    }
    /// Take the eight samples of a batch at once, in order: lane i is sample
    /// i's straight (shaded) colour and opacity, zero opacity where it has none
    /// (such lanes change nothing).  Returns the lane that finished the ray,
    /// if one did.  Only called for methods that have a table.
    fn blend_batch(&mut self, _lanes: &[[f32; 4]; 8]) -> Option<usize> {
        unreachable!("blend_batch is only called for methods with an opacity table")
    }
}

/// Front-to-back compositing in transmittance form: per sample of opacity `a`
/// and colour `c`, `w = T a`, `C += w c`, `T *= 1 - a`, and the opacity is
/// `A = 1 - T`.  It is DESIGN §2's `C += (1 - A) a c; A += (1 - A) a` with
/// `T = 1 - A`, to float32 rounding; the chain from one sample to the next is
/// one multiplication instead of three operations.  A sample of zero opacity
/// changes no bit of `C` or `T`, so skipping it changes nothing.
pub(crate) struct Composite<'t> {
    pub table: &'t Table,
    pub shading: Option<(Shading, [f32; 3])>,
    pub threshold: f32,
    pub rgb: [f32; 3],
    /// Transmittance `T = 1 - A`.
    pub trans: f32,
}

impl Composite<'_> {
    /// The accumulated opacity.
    #[inline(always)]
    pub fn alpha(&self) -> f32 {
        1.0 - self.trans
    }

    /// Add one sample of straight colour `c[..3]` and opacity `c[3]` behind
    /// what the ray holds.
    #[inline(always)]
    fn add(&mut self, c: [f32; 4]) {
        let w = self.trans * c[3];
        self.rgb[0] += w * c[0];
        self.rgb[1] += w * c[1];
        self.rgb[2] += w * c[2];
        self.trans *= 1.0 - c[3];
    }
}

impl Accumulate for Composite<'_> {
    const SKIPS_TRANSPARENT: bool = true;

    #[inline(always)]
    fn skip(&self, cell: Cell) -> bool {
        cell.transparent
    }

    #[inline(always)]
    fn opacity_table(&self) -> Option<&Table> {
        Some(self.table)
    }

    #[inline(always)]
    fn sample(&mut self, v: f32, gradient: impl FnOnce() -> [f32; 3]) -> bool {
        let x = self.table.coord(v);
        if self.table.alpha_at(x) <= 0.0 {
            // adds exactly zero: skipping it changes no bit
            return false;
        }
        self.blend(x, gradient)
    }

    #[inline(always)]
    fn blend(&mut self, x: (usize, f32), gradient: impl FnOnce() -> [f32; 3]) -> bool {
        let factors = self.shading.as_ref().and_then(|(sh, light)| sh.factors(gradient(), *light));
        self.blend_lit(x, factors)
    }

    #[inline(always)]
    fn shading(&self) -> Option<&(Shading, [f32; 3])> {
        self.shading.as_ref()
    }

    #[inline(always)]
    fn blend_lit(&mut self, x: (usize, f32), factors: Option<[f32; 2]>) -> bool {
        // colour and opacity in one four-lane interpolation
        let rgba = self.table.rgba_at(x);
        let (mut c, a) = ([rgba[0], rgba[1], rgba[2]], rgba[3]);
        if let Some(f) = factors {
            Shading::light(&mut c, f);
        }
        self.add([c[0], c[1], c[2], a]);
        self.alpha() >= self.threshold
    }

    #[inline(always)]
    fn blend_batch(&mut self, lanes: &[[f32; 4]; 8]) -> Option<usize> {
        // without a test per sample first (the opacity only grows, so the ray
        // finished inside the batch only if it has finished after it)
        let (rgb, trans) = (self.rgb, self.trans);
        for c in lanes {
            self.add(*c);
        }
        if self.alpha() < self.threshold {
            return None;
        }
        (self.rgb, self.trans) = (rgb, trans);
        for (i, c) in lanes.iter().enumerate() {
            self.add(*c);
            if self.alpha() >= self.threshold {
                return Some(i);
            }
        }
        unreachable!("the same additions reach the same opacity")
    }
}

pub(crate) struct Maximum {
    pub value: f32,
    pub count: u32,
}

impl Accumulate for Maximum {
    #[inline(always)]
    fn skip(&self, cell: Cell) -> bool {
        cell.max <= self.value && self.count > 0 || cell.min > cell.max
    }
    #[inline(always)]
    fn sample(&mut self, v: f32, _g: impl FnOnce() -> [f32; 3]) -> bool {
        self.value = self.value.max(v);
        self.count += 1;
        false
    }
}

pub(crate) struct Minimum {
    pub value: f32,
    pub count: u32,
}

impl Accumulate for Minimum {
    #[inline(always)]
    fn skip(&self, cell: Cell) -> bool {
        cell.min >= self.value && self.count > 0 || cell.min > cell.max
    }
    #[inline(always)]
    fn sample(&mut self, v: f32, _g: impl FnOnce() -> [f32; 3]) -> bool {
        self.value = self.value.min(v);
        self.count += 1;
        false
    }
}

pub(crate) struct Average {
    pub sum: f64,
    pub count: u32,
}

impl Accumulate for Average {
    #[inline(always)]
    fn skip(&self, cell: Cell) -> bool {
        cell.min > cell.max
    }
    #[inline(always)]
    fn sample(&mut self, v: f32, _g: impl FnOnce() -> [f32; 3]) -> bool {
        self.sum += v as f64;
        self.count += 1;
        false
    }
}

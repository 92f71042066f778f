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
}

pub(crate) struct Composite<'t> {
    pub table: &'t Table,
    pub shading: Option<(Shading, [f32; 3])>,
    pub threshold: f32,
    pub rgb: [f32; 3],
    pub alpha: f32,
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
        let w = (1.0 - self.alpha) * a;
        self.rgb[0] += w * c[0];
        self.rgb[1] += w * c[1];
        self.rgb[2] += w * c[2];
        self.alpha += w;
        self.alpha >= self.threshold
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

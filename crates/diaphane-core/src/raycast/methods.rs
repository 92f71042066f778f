//! The render-method registry.
//!
//! A method is an accumulator over the samples of one ray with its own
//! empty-space rule (DESIGN §2): composite skips macrocells whose opacity is
//! zero over their range; maximum skips cells whose max is not above the ray's
//! current max, minimum likewise with min; average skips only cells with no
//! finite voxel.  Every method listed in [`METHODS`] is rendered by the tests.

use crate::image::PartialKind;
use crate::transfer::Table;

use super::shading::Shading;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Method {
    Composite,
    Maximum,
    Minimum,
    Average,
}

/// How partial images of a method combine (between bricks).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Blend {
    /// Premultiplied `over`, in visibility order.
    Over,
    Max,
    Min,
    /// Sum of values and of hit counts.
    Sum,
}

#[derive(Debug, Clone, Copy)]
pub struct MethodInfo {
    pub method: Method,
    pub name: &'static str,
    pub aliases: &'static [&'static str],
    pub description: &'static str,
    pub partial: PartialKind,
    pub blend: Blend,
    /// Whether the transfer function's opacity and the shading apply per sample.
    pub uses_opacity: bool,
}

pub static METHODS: &[MethodInfo] = &[
    MethodInfo {
        method: Method::Composite,
        name: "composite",
        aliases: &["dvr", "emission-absorption"],
        description: "front-to-back emission-absorption compositing through the transfer function",
        partial: PartialKind::Color,
        blend: Blend::Over,
        uses_opacity: true,
    },
    MethodInfo {
        method: Method::Maximum,
        name: "mip",
        aliases: &["maximum", "max"],
        description: "maximum intensity projection; the colour map is applied to the projected value",
        partial: PartialKind::Scalar,
        blend: Blend::Max,
        uses_opacity: false,
    },
    MethodInfo {
        method: Method::Minimum,
        name: "minip",
        aliases: &["minimum", "min"],
        description: "minimum intensity projection; the colour map is applied to the projected value",
        partial: PartialKind::Scalar,
        blend: Blend::Min,
        uses_opacity: false,
    },
    MethodInfo {
        method: Method::Average,
        name: "average",
        aliases: &["mean", "xray"],
        description: "mean of the samples along the ray (a radiograph-like projection)",
        partial: PartialKind::Scalar,
        blend: Blend::Sum,
        uses_opacity: false,
    },
];

impl Method {
    pub fn info(self) -> &'static MethodInfo {
        METHODS.iter().find(|m| m.method == self).expect("every method is registered")
    }

    pub fn from_name(name: &str) -> Option<Method> {
        let n = name.trim().to_ascii_lowercase();
        METHODS
            .iter()
            .find(|m| m.name == n || m.aliases.contains(&n.as_str()))
            .map(|m| m.method)
    }
}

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
    /// use [`crate::macrocell::Classification::climb`]).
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
    /// Take a sample already classified against [`Self::opacity_table`]: its
    /// table coordinate and (positive) step-corrected opacity `a`.  Only called
    /// for methods that have a table.
    fn blend(&mut self, _coord: (usize, f32), _a: f32, _gradient: impl FnOnce() -> [f32; 3]) -> bool {
        unreachable!("blend is only called for methods with an opacity table")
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
        let a = self.table.alpha_at(x);
        if a <= 0.0 {
            // adds exactly zero: skipping it changes no bit
            return false;
        }
        self.blend(x, a, gradient)
    }

    #[inline(always)]
    fn blend(&mut self, x: (usize, f32), a: f32, gradient: impl FnOnce() -> [f32; 3]) -> bool {
        let mut c = self.table.rgb_at(x);
        if let Some((sh, light)) = &self.shading {
            sh.apply(&mut c, gradient(), *light);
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_aliases_resolve() {
        for m in METHODS {
            assert_eq!(Method::from_name(m.name), Some(m.method));
            for a in m.aliases {
                assert_eq!(Method::from_name(a), Some(m.method));
            }
        }
        assert_eq!(Method::from_name("MIP"), Some(Method::Maximum));
        assert_eq!(Method::from_name("nope"), None);
    }
}

//! Blinn–Phong shading with a headlight.
//!
//! The light travels along the ray (it sits at the eye), so the light and view
//! vectors are both `-dir` and the half vector equals them.  Lighting is
//! two-sided (`|n·l|`): the sign of a volume's gradient says which side is denser,
//! not which side faces the viewer.  A zero gradient leaves the sample unshaded.

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shading {
    pub ambient: f32,
    pub diffuse: f32,
    pub specular: f32,
    pub shininess: f32,
}

impl Default for Shading {
    fn default() -> Self {
        Shading { ambient: 0.2, diffuse: 0.7, specular: 0.3, shininess: 20.0 }
    }
}

impl Shading {
    pub fn validate(&self) -> crate::Result<()> {
        for (n, v) in [("ambient", self.ambient), ("diffuse", self.diffuse), ("specular", self.specular)] {
            if !(v >= 0.0 && v.is_finite()) {
                return crate::error::invalid(format!("shading {n} must be >= 0, got {v}"));
            }
        }
        if !(self.shininess > 0.0 && self.shininess.is_finite()) {
            return crate::error::invalid(format!("shading shininess must be > 0, got {}", self.shininess));
        }
        Ok(())
    }

    /// `x ** shininess` for `x` in [0, 1].  A whole exponent up to 256 (every
    /// preset, VTK's default 10) is raised by repeated squaring: a few
    /// multiplications instead of a `powf` call, which took a fifth of a shaded
    /// frame; the result is within a few float32 roundings of `powf`'s.
    #[inline(always)]
    pub fn highlight(&self, x: f32) -> f32 {
        let n = self.shininess as u32;
        if n as f32 != self.shininess || n > 256 {
            return x.powf(self.shininess);
        }
        let (mut r, mut b, mut e) = (1.0f32, x, n);
        while e > 0 {
            if e & 1 == 1 {
                r *= b;
            }
            b *= b;
            e >>= 1;
        }
        r
    }

    /// The Blinn–Phong factors `[diffuse, specular]` of a sample with gradient
    /// `g` (`light` the unit vector towards the light), or `None` when the
    /// gradient is zero or not finite (the sample stays unshaded).
    #[inline(always)]
    pub fn factors(&self, g: [f32; 3], light: [f32; 3]) -> Option<[f32; 2]> {
        let n2 = g[0] * g[0] + g[1] * g[1] + g[2] * g[2];
        if n2 <= 0.0 || !n2.is_finite() {
            return None;
        }
        let inv = 1.0 / n2.sqrt();
        let ndl = ((g[0] * light[0] + g[1] * light[1] + g[2] * light[2]) * inv).abs().min(1.0);
        let diffuse = self.ambient + self.diffuse * ndl;
        let spec = if self.specular > 0.0 { self.specular * self.highlight(ndl) } else { 0.0 };
        Some([diffuse, spec])
    }

    /// Light colour `c` in place with the factors of [`Self::factors`].
    #[inline(always)]
    pub fn light(c: &mut [f32; 3], [diffuse, spec]: [f32; 2]) {
        for x in c.iter_mut() {
            *x = (*x * diffuse + spec).min(1.0);
        }
    }

    /// Shade colour `c` in place; `light` is the unit vector towards the light.
    #[inline(always)]
    pub fn apply(&self, c: &mut [f32; 3], g: [f32; 3], light: [f32; 3]) {
        if let Some(f) = self.factors(g, light) {
            Self::light(c, f);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn highlights_match_powf() {
        for shininess in [1.0f32, 10.0, 20.0, 37.0, 7.5, 300.0] {
            let s = Shading { shininess, ..Default::default() };
            for i in 0..=1000 {
                let x = i as f32 / 1000.0;
                // a chain of up to 16 multiplications: a few float32 roundings
                let (got, want) = (s.highlight(x) as f64, (x as f64).powf(shininess as f64));
                assert!((got - want).abs() <= 4e-6 * want + 1e-36, "{x}^{shininess}: {got} vs {want}");
            }
        }
    }
}

//! The render-method registry: name, aliases, the kind of partial image a
//! method produces and how such images blend.  Every backend implements every
//! method listed in [`METHODS`] (the CPU's accumulators are in
//! `cpu/accumulate.rs`), and the tests render each one.

/// What a method's partial images hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PartialKind {
    /// Premultiplied RGBA.
    Color,
    /// Value and hit count.
    Scalar,
}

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

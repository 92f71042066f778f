//! Several channels and label volumes in one render: the channel list from
//! Python, baked, and handed to the core's multi-channel path
//! (`diaphane_core::cpu::channels`).

use pyo3::prelude::*;

use diaphane_core::backend::{Control, Prepared, RenderParams, RenderStats};
use diaphane_core::cpu::{self, channels::Channels, labels::label_table};
use diaphane_core::grid::volume::{Brick, Voxel};
use diaphane_core::image::PartialImage;
use diaphane_core::scene::shading::Shading;
use diaphane_core::scene::transfer::Table;

use crate::args::{table_of, TfArg};
use crate::handle::{with_view, VolumeHandle};
use crate::{to_py, SceneError};

/// `(kind, handle, what)`: `("scalar", handle, tf points)` or
/// `("labels", handle, [(label, r, g, b, a), ...])`.
pub(crate) type ChannelArg = (String, Py<VolumeHandle>, Py<PyAny>);

enum Kind {
    Scalar(Table),
    Labels(Vec<[f32; 4]>),
}

/// The channels of a request, baked for its step.
pub(crate) struct ChannelSpec {
    items: Vec<(Py<VolumeHandle>, Kind)>,
    shading: Option<Shading>,
}

impl ChannelSpec {
    pub(crate) fn new(py: Python<'_>, args: Vec<ChannelArg>, table_size: usize, step: f64,
                      shading: Option<Shading>) -> PyResult<Self> {
        let mut items = Vec::with_capacity(args.len());
        for (i, (kind, handle, what)) in args.into_iter().enumerate() {
            let what = what.bind(py);
            let k = match kind.as_str() {
                "scalar" => Kind::Scalar(table_of(&what.extract::<TfArg>()?, table_size, step)?),
                "labels" => {
                    let colors: Vec<(u32, f32, f32, f32, f32)> = what.extract()?;
                    let colors: Vec<(u32, [f32; 4])> = colors.into_iter().map(|c| (c.0, [c.1, c.2, c.3, c.4])).collect();
                    Kind::Labels(label_table(&colors, step).map_err(to_py)?)
                }
                other => {
                    return Err(SceneError::new_err(format!("channel {i}: kind must be scalar or labels, got {other:?}")))
                }
            };
            items.push((handle, k));
        }
        Ok(ChannelSpec { items, shading })
    }

    /// Render `brick` (the lattice and ownership) with these channels.
    pub(crate) fn render<T: Voxel>(
        &self,
        brick: &Brick<'_, T>,
        prepared: &Prepared<'_>,
        params: &RenderParams,
        control: &Control,
    ) -> diaphane_core::Result<(PartialImage, RenderStats)> {
        let mut set = Channels::default();
        for (handle, kind) in &self.items {
            let h = handle.get();
            if h.stored_lo != brick.stored.lo || h.shape != brick.data.shape() || h.grid.dims != brick.grid.dims {
                return Err(diaphane_core::Error::Shape(format!(
                    "a channel stores {:?} voxels at {:?} of {:?}; the brick {:?} at {:?} of {:?}",
                    h.shape, h.stored_lo, h.grid.dims, brick.data.shape(), brick.stored.lo, brick.grid.dims
                )));
            }
            match kind {
                Kind::Scalar(table) => with_view!(h, v => set.push_scalar(v, table, &brick.grid, self.shading)),
                Kind::Labels(lut) => with_view!(h, v => set.push_labels(v, lut, &brick.grid, brick.stored.lo, self.shading)),
            }
        }
        cpu::render_channels(brick, prepared, params, control, &set)
    }
}

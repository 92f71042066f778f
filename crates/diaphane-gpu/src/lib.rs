//! diaphane-gpu: the renderer on a GPU through wgpu (Vulkan, Metal, DX12; Mesa's
//! lavapipe runs it on the CPU).
//!
//! The scene is the backend-neutral one of `diaphane-core` (camera, baked table,
//! lattice step, method, brick with ghost layers, image rectangle) and the image
//! comes back as the same partial image.  Two techniques share the bricks:
//! ray casting in a compute shader (`raycast.rs`, the CPU renderer's lattice,
//! ownership and skipping) and view-aligned texture slicing in a render
//! pipeline (`slices.rs`).  Values are sampled through hardware-filtered 3D
//! textures: uint8 as r8unorm, uint16 / int16 as r16unorm / r16snorm where the
//! adapter can filter them (else r32float), float32 as r32float where
//! `float32-filterable` exists (else the shader filters by hand); never
//! r16float for integer data.  Texture coordinates go through texel centres, so
//! voxel `i` is sampled exactly at its centre.
//!
//! The house: `device.rs` (adapter, device, formats, features, pipelines),
//! `residency.rs` (bricks within the budget: upload, LRU eviction), `frame.rs`
//! (per-frame buffers reused across frames), `params.rs` (the uniform block,
//! one `#[repr(C)]` struct mirrored in the WGSL).
//!
//! A volume larger than the device's 3D texture limit or than the memory budget
//! is split into bricks (the core's kd split, ghost layers included) that are
//! uploaded, rendered in visibility order with the per-pixel state carried from
//! brick to brick, and evicted least recently used.  Every allocation is counted
//! against the budget, which is never exceeded.  Dispatch time is measured with
//! timestamp queries where the adapter has them, else until a completed fence.

mod device;
mod frame;
mod params;
mod passes;
mod raycast;
mod residency;
mod slices;

use diaphane_core::backend::RenderParams;
use diaphane_core::grid::volume::Brick;
use diaphane_core::image::PartialImage;
use diaphane_core::scene::camera::RayFrame;
use thiserror::Error;

pub use device::{adapters, AdapterSummary, Format, Gpu, GpuVoxel};
pub use params::Params;

use frame::FrameBuffers;
use residency::Residency;

#[derive(Debug, Error)]
pub enum GpuError {
    #[error("no GPU adapter: {0}")]
    NoAdapter(String),
    #[error("the GPU device could not be opened: {0}")]
    Device(String),
    #[error("{0}")]
    Invalid(String),
    #[error("GPU memory budget of {budget} bytes is too small: one brick with its buffers needs {need}")]
    Budget { budget: u64, need: u64 },
    #[error("GPU error: {0}")]
    Backend(String),
    #[error("render cancelled")]
    Cancelled,
}

pub type Result<T> = std::result::Result<T, GpuError>;

/// Options of a GPU volume.
#[derive(Debug, Clone, Default)]
pub struct GpuOptions {
    /// Bytes of GPU memory this volume may use (textures and buffers); None: no limit
    /// beyond the device's texture size.
    pub budget: Option<u64>,
    /// Force a texture format (tests of each format).
    pub format: Option<Format>,
    /// Ghost planes (low, high) each GPU brick stores around what it owns:
    /// None for the shading ghosts; pre-integration needs ⌈step⌉ + 1 on both
    /// sides (`diaphane_core::scene::preint::ghost_layers`).
    pub ghosts: Option<(usize, usize)>,
}

/// What one render did and what it cost.
#[derive(Debug, Clone, Default)]
pub struct GpuStats {
    /// Samples interpolated (ray casting, as the CPU counts them; slicing: the
    /// fragments of its planes).
    pub samples: u64,
    /// GPU execution time of the passes (timestamp queries) or, without them, the
    /// time until the GPU finished (completed fence).
    pub gpu_seconds: f64,
    pub timed_with: &'static str,
    /// Bricks uploaded for this render, and the seconds it took.
    pub upload_seconds: f64,
    pub uploads: u64,
    pub evictions: u64,
    /// = gpu_seconds: the passes alone
    pub dispatch_seconds: f64,
    /// from the passes' end to the image in host memory (the bounding rectangle only)
    pub readback_seconds: f64,
    pub bricks: usize,
    pub passes: usize,
    pub format: &'static str,
    pub manual_filtering: bool,
    pub bytes_in_use: u64,
    pub peak_bytes: u64,
    /// buffers created by the frames so far (constant once the size is steady)
    pub frame_allocations: u64,
}

/// GPU state of one volume (or CPU brick): its bricks, what is resident, and
/// the frame buffers kept between renders.
pub struct GpuVolume {
    key: ([usize; 3], [isize; 3]),
    res: Residency,
    frame: FrameBuffers,
    manual: bool,
    stats: GpuStats,
    slices: slices::SliceState,
}

impl GpuVolume {
    /// Plan the GPU bricks of a CPU brick (one unless limits or the budget say otherwise).
    pub fn new<T: GpuVoxel>(gpu: &Gpu, cpu: &Brick<'_, T>, opts: &GpuOptions) -> Result<GpuVolume> {
        let (format, manual) = gpu.choose_format::<T>(opts.format)?;
        let ghosts = opts.ghosts.unwrap_or(diaphane_core::grid::volume::ghost_layers(true));
        let res = Residency::plan(gpu, cpu, format, opts.budget, ghosts)?;
        let d = cpu.data;
        Ok(GpuVolume {
            key: (d.shape(), d.strides()),
            res,
            frame: FrameBuffers::default(),
            manual,
            stats: GpuStats::default(),
            slices: Default::default(),
        })
    }

    pub fn brick_count(&self) -> usize {
        self.res.bricks.len()
    }

    /// The start of every render: the data is the planned one; the rays'
    /// frame, the empty image of the rectangle, fresh stats.
    fn start<T: GpuVoxel>(&mut self, cpu: &Brick<'_, T>, params: &RenderParams) -> Result<(RayFrame, PartialImage)> {
        if self.key != (cpu.data.shape(), cpu.data.strides()) {
            return Err(GpuError::Invalid("GPU volume planned for other data".into()));
        }
        let frame = params.ray_frame(cpu.grid.origin).map_err(|e| GpuError::Invalid(e.to_string()))?;
        diaphane_core::cpu::clip::voxel_planes(params, &cpu.grid).map_err(|e| GpuError::Invalid(e.to_string()))?;
        self.begin_stats();
        Ok((frame, PartialImage::empty_for(params.width, params.height, params.rect, params.method)))
    }

    /// The pre-integrated table of a render that pre-integrates (None when it
    /// does not), after the checks the CPU makes: composite only, the table
    /// given, the ghost planes stored by the CPU brick and by every GPU brick.
    fn check_preint<'t, T: GpuVoxel>(
        &self,
        cpu: &Brick<'_, T>,
        params: &RenderParams,
        preint: Option<&'t diaphane_core::scene::preint::PreTable>,
    ) -> Result<Option<&'t diaphane_core::scene::preint::PreTable>> {
        if !params.preintegrated {
            return Ok(None);
        }
        if params.method != diaphane_core::scene::methods::Method::Composite {
            return Err(GpuError::Invalid(format!(
                "preintegrated needs the composite method, got {}",
                params.method.info().name
            )));
        }
        let Some(pt) = preint else {
            return Err(GpuError::Invalid("preintegrated render without a pre-integrated table".into()));
        };
        let shade = params.shading.is_some();
        let layers = diaphane_core::scene::preint::ghost_layers(params.step, shade);
        let why = format!("pre-integrated at step {}", params.step);
        cpu.check_layers(layers, &why).map_err(|e| GpuError::Invalid(e.to_string()))?;
        let dims = cpu.grid.dims;
        for b in &self.res.bricks {
            for (a, &n) in dims.iter().enumerate() {
                let lo = b.leaf.owned.lo[a].saturating_sub(layers.0).max(cpu.stored.lo[a]);
                let hi = (b.leaf.owned.hi[a] + layers.1).min(n).min(cpu.stored.hi[a]);
                if b.stored.lo[a] > lo || b.stored.hi[a] < hi {
                    return Err(GpuError::Invalid(format!(
                        "the GPU bricks store fewer ghost planes than {why} needs (planned for another step)"
                    )));
                }
            }
        }
        Ok(Some(pt))
    }

    /// Whether gradients come from filtered samples: not where the shader
    /// filters by hand (texel loads are cheaper then) nor for r8unorm, which
    /// llvmpipe filters to 8 bits (the difference of two such samples loses
    /// the gradient's direction).
    fn filtered_gradient(&self) -> bool {
        !self.manual && self.res.format != Format::R8Unorm
    }

    fn begin_stats(&mut self) {
        self.res.traffic = Default::default();
        self.stats = GpuStats {
            format: self.res.format.name(),
            manual_filtering: self.manual,
            bricks: self.res.bricks.len(),
            timed_with: "completed fence",
            ..Default::default()
        };
    }

    fn end_stats(&mut self, passes: usize) -> GpuStats {
        let t = &self.res.traffic;
        self.stats.upload_seconds = t.upload_seconds;
        self.stats.uploads = t.uploads;
        self.stats.evictions = t.evictions;
        self.stats.passes = passes;
        self.stats.bytes_in_use = self.res.used;
        self.stats.peak_bytes = self.res.peak;
        self.stats.frame_allocations = self.frame.allocations + self.slices.allocations();
        self.stats.clone()
    }
}

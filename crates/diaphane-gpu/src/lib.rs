//! diaphane-gpu: the ray caster on a GPU through wgpu compute shaders.
//!
//! The scene is the backend-neutral one of `diaphane-core` (camera, baked table,
//! lattice step, method, brick with ghost layers, image rectangle) and the image
//! comes back as the same partial image.  Values are sampled through
//! hardware-filtered 3D textures: uint8 as r8unorm, uint16 / int16 as
//! r16unorm / r16snorm where the adapter can filter them (else r32float),
//! float32 as r32float where `float32-filterable` exists (else the shader
//! filters by hand); never r16float for integer data.  Texture coordinates go
//! through texel centres, so voxel `i` is sampled exactly at its centre.
//!
//! A volume larger than the device's 3D texture limit or than the memory budget
//! is split into bricks (a kd-tree, ghost layers included) that are uploaded,
//! rendered in visibility order with the per-pixel state carried from brick to
//! brick, and evicted least recently used.  Every allocation is counted against
//! the budget, which is never exceeded.  Render time is measured with timestamp
//! queries where the adapter has them, else after the GPU has finished (a
//! completed fence), never when the dispatch returns.

use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::sync::mpsc;
use std::time::Instant;

use diaphane_core::backend::{Control, RenderParams};
use diaphane_core::grid::kdtree::{self, Leaf};
use diaphane_core::grid::macrocell::{Classification, MacrocellGrid};
use diaphane_core::grid::volume::{Brick, Grid, IndexBox, Region, StridedView, Voxel};
use diaphane_core::image::{PartialData, PartialImage, Rect};
use diaphane_core::scene::methods::Method;
use diaphane_core::scene::transfer::Table;
use thiserror::Error;

const SHADER: &str = include_str!("raycast.wgsl");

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

/// Texture formats the backend uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Format {
    R8Unorm,
    R16Unorm,
    R16Snorm,
    R32Float,
}

impl Format {
    fn wgpu(self) -> wgpu::TextureFormat {
        match self {
            Format::R8Unorm => wgpu::TextureFormat::R8Unorm,
            Format::R16Unorm => wgpu::TextureFormat::R16Unorm,
            Format::R16Snorm => wgpu::TextureFormat::R16Snorm,
            Format::R32Float => wgpu::TextureFormat::R32Float,
        }
    }
    pub fn bytes(self) -> usize {
        match self {
            Format::R8Unorm => 1,
            Format::R16Unorm | Format::R16Snorm => 2,
            Format::R32Float => 4,
        }
    }
    /// Data value = texel * scale + offset.
    fn scale(self) -> f32 {
        match self {
            Format::R8Unorm => 255.0,
            Format::R16Unorm => 65535.0,
            Format::R16Snorm => 32767.0,
            Format::R32Float => 1.0,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Format::R8Unorm => "r8unorm",
            Format::R16Unorm => "r16unorm",
            Format::R16Snorm => "r16snorm",
            Format::R32Float => "r32float",
        }
    }
}

/// A voxel type's texel encoding.
pub trait GpuVoxel: Voxel {
    /// Preferred format, in order, given what the adapter can filter.
    fn candidates() -> &'static [Format];
    fn push(self, format: Format, out: &mut Vec<u8>);
}

macro_rules! gpu_voxel {
    ($t:ty, [$($f:expr),*], |$v:ident, $fmt:ident, $out:ident| $body:expr) => {
        impl GpuVoxel for $t {
            fn candidates() -> &'static [Format] { &[$($f),*] }
            #[inline]
            fn push(self, $fmt: Format, $out: &mut Vec<u8>) { let $v = self; $body }
        }
    };
}
gpu_voxel!(u8, [Format::R8Unorm, Format::R32Float], |v, f, out| match f {
    Format::R8Unorm => out.push(v),
    _ => out.extend_from_slice(&(v as f32).to_le_bytes()),
});
gpu_voxel!(u16, [Format::R16Unorm, Format::R32Float], |v, f, out| match f {
    Format::R16Unorm => out.extend_from_slice(&v.to_le_bytes()),
    _ => out.extend_from_slice(&(v as f32).to_le_bytes()),
});
gpu_voxel!(i16, [Format::R16Snorm, Format::R32Float], |v, f, out| match f {
    // snorm decodes max(c / 32767, -1): -32768 reads as -32767, the one value it cannot hold
    Format::R16Snorm => out.extend_from_slice(&v.to_le_bytes()),
    _ => out.extend_from_slice(&(v as f32).to_le_bytes()),
});
gpu_voxel!(f32, [Format::R32Float], |v, _f, out| out.extend_from_slice(&v.to_le_bytes()));

/// What the adapter is and can do.
#[derive(Debug, Clone)]
pub struct AdapterSummary {
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub is_cpu: bool,
    pub max_texture_3d: u32,
    pub float32_filterable: bool,
    pub norm16_filterable: bool,
    pub timestamps: bool,
}

/// An open GPU device with the ray-casting pipeline.
pub struct Gpu {
    device: wgpu::Device,
    queue: wgpu::Queue,
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    sampler: wgpu::Sampler,
    pub summary: AdapterSummary,
    timestamp_period: f32,
}

fn device_type(t: wgpu::DeviceType) -> &'static str {
    match t {
        wgpu::DeviceType::Other => "other",
        wgpu::DeviceType::IntegratedGpu => "integrated GPU",
        wgpu::DeviceType::DiscreteGpu => "discrete GPU",
        wgpu::DeviceType::VirtualGpu => "virtual GPU",
        wgpu::DeviceType::Cpu => "CPU",
    }
}

impl Gpu {
    /// Open the best adapter (high performance first).
    pub fn new() -> Result<Gpu> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            apply_limit_buckets: false,
        }))
        .map_err(|e| GpuError::NoAdapter(format!("{e} (install a Vulkan, Metal or DX12 driver; on Linux without a GPU, Mesa's lavapipe: mesa-vulkan-drivers)")))?;
        let info = adapter.get_info();
        let feats = adapter.features();
        let filterable = |f: wgpu::TextureFormat| {
            adapter.get_texture_format_features(f).flags.contains(wgpu::TextureFormatFeatureFlags::FILTERABLE)
        };
        let mut want = wgpu::Features::empty();
        let f32f = feats.contains(wgpu::Features::FLOAT32_FILTERABLE);
        if f32f {
            want |= wgpu::Features::FLOAT32_FILTERABLE;
        }
        let n16 = feats.contains(wgpu::Features::TEXTURE_FORMAT_16BIT_NORM);
        if n16 {
            want |= wgpu::Features::TEXTURE_FORMAT_16BIT_NORM;
        }
        let ts = feats.contains(wgpu::Features::TIMESTAMP_QUERY);
        if ts {
            want |= wgpu::Features::TIMESTAMP_QUERY;
        }
        let alimits = adapter.limits();
        let mut limits = wgpu::Limits::default().using_resolution(alimits.clone());
        limits.max_texture_dimension_3d = alimits.max_texture_dimension_3d;
        limits.max_storage_buffer_binding_size = alimits.max_storage_buffer_binding_size;
        limits.max_buffer_size = alimits.max_buffer_size;
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("diaphane"),
            required_features: want,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| GpuError::Device(e.to_string()))?;
        // errors inside a render are captured by its error scopes; anything else is
        // reported, never a panic across the Python boundary
        device.on_uncaptured_error(std::sync::Arc::new(|e: wgpu::Error| {
            eprintln!("diaphane: GPU error: {e}");
        }));
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("raycast"),
            source: wgpu::ShaderSource::Wgsl(SHADER.into()),
        });
        let storage = |binding: u32, read_only: bool| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Storage { read_only },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("raycast"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 1,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: true },
                        view_dimension: wgpu::TextureViewDimension::D3,
                        multisampled: false,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 2,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering),
                    count: None,
                },
                storage(3, true),
                storage(4, true),
                storage(5, true),
                storage(6, false),
                storage(7, false),
            ],
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("raycast"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some("raycast"),
            layout: Some(&pl),
            module: &module,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        });
        let sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("trilinear"),
            address_mode_u: wgpu::AddressMode::ClampToEdge,
            address_mode_v: wgpu::AddressMode::ClampToEdge,
            address_mode_w: wgpu::AddressMode::ClampToEdge,
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            mipmap_filter: wgpu::MipmapFilterMode::Nearest,
            ..Default::default()
        });
        let summary = AdapterSummary {
            name: info.name.clone(),
            backend: format!("{:?}", info.backend),
            device_type: device_type(info.device_type).to_string(),
            is_cpu: info.device_type == wgpu::DeviceType::Cpu,
            max_texture_3d: limits.max_texture_dimension_3d,
            float32_filterable: f32f && filterable(wgpu::TextureFormat::R32Float),
            norm16_filterable: n16 && filterable(wgpu::TextureFormat::R16Unorm),
            timestamps: ts,
        };
        let timestamp_period = queue.get_timestamp_period();
        Ok(Gpu { device, queue, pipeline, layout, sampler, summary, timestamp_period })
    }

    fn choose_format<T: GpuVoxel>(&self, force: Option<Format>) -> Result<(Format, bool)> {
        if let Some(f) = force {
            if !T::candidates().contains(&f) {
                let names: Vec<&str> = T::candidates().iter().map(|c| c.name()).collect();
                return Err(GpuError::Invalid(format!(
                    "{} voxels cannot use the {} texture format (possible: {})",
                    T::NAME,
                    f.name(),
                    names.join(", ")
                )));
            }
            if matches!(f, Format::R16Unorm | Format::R16Snorm) && !self.summary.norm16_filterable {
                return Err(GpuError::Invalid(format!("this adapter cannot filter {}", f.name())));
            }
            return Ok((f, f == Format::R32Float && !self.summary.float32_filterable));
        }
        for &f in T::candidates() {
            let ok = match f {
                Format::R8Unorm => true,
                Format::R16Unorm | Format::R16Snorm => self.summary.norm16_filterable,
                Format::R32Float => true,
            };
            if ok {
                return Ok((f, f == Format::R32Float && !self.summary.float32_filterable));
            }
        }
        Ok((Format::R32Float, !self.summary.float32_filterable))
    }

    fn wait(&self) -> Result<()> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map(|_| ())
            .map_err(|e| GpuError::Backend(e.to_string()))
    }
}

/// Options of one GPU render.
#[derive(Debug, Clone, Default)]
pub struct GpuOptions {
    /// Bytes of GPU memory this volume may use (textures and buffers); None: no limit
    /// beyond the device's texture size.
    pub budget: Option<u64>,
    /// Force a texture format (tests of each format).
    pub format: Option<Format>,
}

#[derive(Debug, Clone, Default)]
pub struct GpuStats {
    /// Samples interpolated (as the CPU counts them).
    pub samples: u64,
    /// GPU execution time of the passes (timestamp queries) or, without them, the
    /// time until the GPU finished (completed fence).
    pub gpu_seconds: f64,
    pub timed_with: &'static str,
    pub upload_seconds: f64,
    pub uploads: u64,
    pub evictions: u64,
    pub bricks: usize,
    pub passes: usize,
    pub format: &'static str,
    pub manual_filtering: bool,
    pub bytes_in_use: u64,
    pub peak_bytes: u64,
}

struct Resident {
    texture: wgpu::Texture,
    view: wgpu::TextureView,
    clear: wgpu::Buffer,
    minmax: wgpu::Buffer,
    bytes: u64,
    table_key: u64,
    last_used: u64,
}

struct GpuBrick {
    /// the leaf of the core's kd split: owned planes and the splits above them
    leaf: Leaf,
    stored: IndexBox,
    cells: MacrocellGrid,
}

/// GPU state of one volume (or CPU brick): its GPU bricks and what is resident.
pub struct GpuVolume {
    key: (usize, [usize; 3], [isize; 3]),
    bricks: Vec<GpuBrick>,
    resident: HashMap<usize, Resident>,
    budget: Option<u64>,
    format: Format,
    manual: bool,
    used: u64,
    peak: u64,
    clock: u64,
    stats: GpuStats,
}

impl GpuVolume {
    /// Plan the GPU bricks of a CPU brick (one unless limits or the budget say otherwise).
    pub fn new<T: GpuVoxel>(gpu: &Gpu, cpu: &Brick<'_, T>, opts: &GpuOptions) -> Result<GpuVolume> {
        let (format, manual) = gpu.choose_format::<T>(opts.format)?;
        let max3d = gpu.summary.max_texture_3d as usize;
        let dims = cpu.grid.dims;
        let stored_bounds = cpu.stored;
        let budget = opts.budget;
        // a brick must leave room for its cell buffers and the image buffers: use a third
        let fits = |b: &IndexBox| {
            let s = b.size();
            let inside = (0..3).all(|a| b.lo[a] >= stored_bounds.lo[a] && b.hi[a] <= stored_bounds.hi[a]);
            let bytes = (s[0] * s[1] * s[2] * format.bytes()) as u64;
            inside && s.iter().all(|&n| n <= max3d) && budget.map(|m| bytes * 3 <= m).unwrap_or(true)
        };
        // the data's own owned box; ghost planes beyond the CPU brick's stored box are not there
        let clip = |b: IndexBox| {
            let mut c = b;
            for a in 0..3 {
                c.lo[a] = c.lo[a].max(stored_bounds.lo[a]);
                c.hi[a] = c.hi[a].min(stored_bounds.hi[a]);
            }
            c
        };
        let leaves = kdtree::split_until(cpu.owned, &|b: &IndexBox| fits(&clip(b.grown(dims, true))))
            .map_err(|_| GpuError::Invalid("a brick of one voxel plane does not fit the GPU limits".into()))?;
        let mut bricks = Vec::new();
        for leaf in leaves {
            let stored = clip(leaf.owned.grown(dims, true));
            let sub = cpu.data.sub(
                [stored.lo[0] - cpu.stored.lo[0], stored.lo[1] - cpu.stored.lo[1], stored.lo[2] - cpu.stored.lo[2]],
                stored.size(),
            )
            .map_err(|e| GpuError::Invalid(e.to_string()))?;
            let cells = MacrocellGrid::build(&sub);
            bricks.push(GpuBrick { leaf, stored, cells });
        }
        let d = cpu.data;
        Ok(GpuVolume {
            key: (0, d.shape(), d.strides()),
            bricks,
            resident: HashMap::new(),
            budget,
            format,
            manual,
            used: 0,
            peak: 0,
            clock: 0,
            stats: GpuStats::default(),
        })
    }

    pub fn brick_count(&self) -> usize {
        self.bricks.len()
    }

    fn account(&mut self, add: u64) -> Result<()> {
        if let Some(b) = self.budget {
            if self.used + add > b {
                return Err(GpuError::Budget { budget: b, need: self.used + add });
            }
        }
        self.used += add;
        self.peak = self.peak.max(self.used);
        Ok(())
    }

    fn evict_for(&mut self, gpu: &Gpu, need: u64, keep: usize) -> Result<()> {
        let Some(budget) = self.budget else { return Ok(()) };
        while self.used + need > budget {
            let victim = self
                .resident
                .iter()
                .filter(|(i, _)| **i != keep)
                .min_by_key(|(_, r)| r.last_used)
                .map(|(i, _)| *i);
            let Some(v) = victim else {
                return Err(GpuError::Budget { budget, need: self.used + need });
            };
            gpu.wait()?; // nothing in flight may still read it
            if let Some(r) = self.resident.remove(&v) {
                r.texture.destroy();
                r.clear.destroy();
                r.minmax.destroy();
                self.used -= r.bytes;
                self.stats.evictions += 1;
            }
        }
        Ok(())
    }

    fn ensure<T: GpuVoxel>(&mut self, gpu: &Gpu, cpu: &Brick<'_, T>, i: usize, table: &Table) -> Result<()> {
        self.clock += 1;
        let clock = self.clock;
        let key = table.fingerprint();
        if let Some(r) = self.resident.get_mut(&i) {
            r.last_used = clock;
            if r.table_key != key {
                let cl = self.bricks[i].cells.classify(table);
                gpu.queue.write_buffer(&r.clear, 0, &flags_bytes(&cl));
                r.table_key = key;
            }
            return Ok(());
        }
        let size = self.bricks[i].stored.size();
        let tex_bytes = (size[0] * size[1] * size[2] * self.format.bytes()) as u64;
        let ncells = self.bricks[i].cells.len().max(1) as u64;
        let bytes = tex_bytes + ncells * 4 + ncells * 8;
        self.evict_for(gpu, bytes, usize::MAX)?;
        self.account(bytes)?;
        let b = &self.bricks[i];
        let t0 = Instant::now();
        let texture = gpu.device.create_texture(&wgpu::TextureDescriptor {
            label: Some("brick"),
            size: wgpu::Extent3d {
                width: size[0] as u32,
                height: size[1] as u32,
                depth_or_array_layers: size[2] as u32,
            },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D3,
            format: self.format.wgpu(),
            usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
            view_formats: &[],
        });
        // upload slab by slab: never a full converted copy of the brick in memory
        let sub = cpu
            .data
            .sub(
                [b.stored.lo[0] - cpu.stored.lo[0], b.stored.lo[1] - cpu.stored.lo[1], b.stored.lo[2] - cpu.stored.lo[2]],
                size,
            )
            .map_err(|e| GpuError::Invalid(e.to_string()))?;
        let slab = (4 << 20) / (size[0] * size[1] * self.format.bytes()).max(1);
        let slab = slab.clamp(1, size[2]);
        let mut buf = Vec::with_capacity(size[0] * size[1] * slab * self.format.bytes());
        let mut z0 = 0;
        while z0 < size[2] {
            let z1 = (z0 + slab).min(size[2]);
            buf.clear();
            for k in z0..z1 {
                for j in 0..size[1] {
                    let base = sub.offset(0, j, k);
                    for ii in 0..size[0] {
                        // SAFETY: indices inside the sub-view
                        let v = unsafe { sub.raw(base + ii as isize * sub.strides()[0]) };
                        v.push(self.format, &mut buf);
                    }
                }
            }
            gpu.queue.write_texture(
                wgpu::TexelCopyTextureInfo {
                    texture: &texture,
                    mip_level: 0,
                    origin: wgpu::Origin3d { x: 0, y: 0, z: z0 as u32 },
                    aspect: wgpu::TextureAspect::All,
                },
                &buf,
                wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some((size[0] * self.format.bytes()) as u32),
                    rows_per_image: Some(size[1] as u32),
                },
                wgpu::Extent3d { width: size[0] as u32, height: size[1] as u32, depth_or_array_layers: (z1 - z0) as u32 },
            );
            z0 = z1;
        }
        let cl = b.cells.classify(table);
        let clear = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("clear cells"),
            size: ncells * 4,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        gpu.queue.write_buffer(&clear, 0, &flags_bytes(&cl));
        let minmax = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("minmax"),
            size: ncells * 8,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mm: Vec<u8> = b.cells.minmax.iter().flat_map(|c| [c[0].to_le_bytes(), c[1].to_le_bytes()]).flatten().collect();
        gpu.queue.write_buffer(&minmax, 0, &mm);
        gpu.wait()?;
        self.stats.upload_seconds += t0.elapsed().as_secs_f64();
        self.stats.uploads += 1;
        let view = texture.create_view(&wgpu::TextureViewDescriptor::default());
        self.resident.insert(i, Resident { texture, view, clear, minmax, bytes, table_key: key, last_used: clock });
        Ok(())
    }

    /// Render `cpu` (the data this GpuVolume was planned for) into `params.rect`.
    pub fn render<T: GpuVoxel>(
        &mut self,
        gpu: &Gpu,
        cpu: &Brick<'_, T>,
        table: &Table,
        params: &RenderParams,
        control: &Control,
    ) -> Result<(PartialImage, GpuStats)> {
        let d = cpu.data;
        if self.key.1 != d.shape() || self.key.2 != d.strides() {
            return Err(GpuError::Invalid("GPU volume planned for other data".into()));
        }
        let frame = params.ray_frame(cpu.grid.origin).map_err(|e| GpuError::Invalid(e.to_string()))?;
        let r = params.rect;
        let method = params.method;
        let kind = method.info().partial;
        let (rw, rh) = (r.width() as usize, r.height() as usize);
        let npix = rw * rh;
        self.stats = GpuStats {
            format: self.format.name(),
            manual_filtering: self.manual,
            bricks: self.bricks.len(),
            ..Default::default()
        };
        let mut image = PartialImage::new(params.width, params.height, r, kind);
        if npix == 0 {
            return Ok((image, self.stats.clone()));
        }
        // per-frame buffers, counted against the budget
        let acc_bytes = (npix * 16) as u64;
        let frame_bytes = acc_bytes * 2 + (npix * 8) as u64 + (table.len() * 16) as u64 + UNIFORM_BYTES as u64;
        self.evict_for(gpu, frame_bytes, usize::MAX)?;
        self.account(frame_bytes)?;
        let oom = gpu.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = gpu.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let result = self.render_passes(gpu, cpu, table, params, &frame, npix, acc_bytes, control);
        let errors = [pollster::block_on(validation.pop()), pollster::block_on(oom.pop())];
        self.used -= frame_bytes;
        if let Some(e) = errors.into_iter().flatten().next() {
            return Err(GpuError::Backend(e.to_string()));
        }
        let (acc, gpu_seconds, timed_with, passes) = result?;
        let samples = self.stats.samples;
        self.stats.gpu_seconds = gpu_seconds;
        self.stats.samples = samples;
        self.stats.timed_with = timed_with;
        self.stats.passes = passes;
        self.stats.bytes_in_use = self.used;
        self.stats.peak_bytes = self.peak;
        match &mut image.data {
            PartialData::Color(c) => c.copy_from_slice(&acc),
            PartialData::Scalar { value, count } => {
                for i in 0..npix {
                    value[i] = acc[i * 4];
                    count[i] = acc[i * 4 + 1] as u32;
                }
            }
        }
        image.update_bbox();
        Ok((image, self.stats.clone()))
    }

    #[allow(clippy::too_many_arguments)]
    fn render_passes<T: GpuVoxel>(
        &mut self,
        gpu: &Gpu,
        cpu: &Brick<'_, T>,
        table: &Table,
        params: &RenderParams,
        frame: &diaphane_core::scene::camera::RayFrame,
        npix: usize,
        acc_bytes: u64,
        control: &Control,
    ) -> Result<(Vec<f32>, f64, &'static str, usize)> {
        let dev = &gpu.device;
        let method = params.method;
        let (ident, method_id) = match method {
            Method::Composite => ([0.0f32, 0.0, 0.0, 0.0], 0u32),
            Method::Maximum => ([-3.0e38, 0.0, 0.0, 0.0], 1),
            Method::Minimum => ([3.0e38, 0.0, 0.0, 0.0], 2),
            Method::Average => ([0.0, 0.0, 0.0, 0.0], 3),
        };
        let acc = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("accumulator"),
            size: acc_bytes,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let init: Vec<u8> = (0..npix).flat_map(|_| ident.iter().flat_map(|v| v.to_le_bytes())).collect();
        gpu.queue.write_buffer(&acc, 0, &init);
        let taken = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("samples"),
            size: (npix * 4) as u64,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        gpu.queue.write_buffer(&taken, 0, &vec![0u8; npix * 4]);
        let taken_read = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("samples read"),
            size: (npix * 4) as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let readback = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: acc_bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let tf_bytes: Vec<u8> = table.rgba.iter().flat_map(|e| e.iter().flat_map(|v| v.to_le_bytes())).collect();
        let tfbuf = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("table"),
            size: tf_bytes.len() as u64,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        gpu.queue.write_buffer(&tfbuf, 0, &tf_bytes);
        let uniform = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("params"),
            size: UNIFORM_BYTES as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let queries = gpu.summary.timestamps.then(|| {
            (
                dev.create_query_set(&wgpu::QuerySetDescriptor {
                    label: Some("timestamps"),
                    ty: wgpu::QueryType::Timestamp,
                    count: 2,
                }),
                dev.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("timestamps"),
                    size: 16,
                    usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                    mapped_at_creation: false,
                }),
                dev.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("timestamps read"),
                    size: 16,
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                }),
            )
        });
        let grid = cpu.grid;
        let leaves: Vec<Leaf> = self.bricks.iter().map(|b| b.leaf.clone()).collect();
        let order = kdtree::visibility_order(&leaves, &params.index_camera(grid.origin), &grid);
        let mut passes = 0usize;
        let mut gpu_ns = 0.0f64;
        let mut fence = 0.0f64;
        for &bi in &order {
            if control.cancel.load(Ordering::Relaxed) {
                return Err(GpuError::Cancelled);
            }
            let mut region = Region::owned_voxels(&grid, &self.bricks[bi].leaf.owned);
            if let Some((lo, hi)) = params.crop {
                let to_voxel = |p: [f64; 3]| [0, 1, 2].map(|a| (p[a] - grid.origin[a]) / grid.spacing[a]);
                region = region.crop(to_voxel(lo), to_voxel(hi));
            }
            if region.is_empty() {
                continue;
            }
            self.ensure(gpu, cpu, bi, table)?;
            let b = &self.bricks[bi];
            let res = &self.resident[&bi];
            let u = uniform_bytes(params, frame, &grid, &region, b, self.format, self.manual, table, method_id);
            gpu.queue.write_buffer(&uniform, 0, &u);
            let bind = dev.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("raycast"),
                layout: &gpu.layout,
                entries: &[
                    wgpu::BindGroupEntry { binding: 0, resource: uniform.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 1, resource: wgpu::BindingResource::TextureView(&res.view) },
                    wgpu::BindGroupEntry { binding: 2, resource: wgpu::BindingResource::Sampler(&gpu.sampler) },
                    wgpu::BindGroupEntry { binding: 3, resource: tfbuf.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 4, resource: res.clear.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 5, resource: res.minmax.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 6, resource: acc.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 7, resource: taken.as_entire_binding() },
                ],
            });
            let mut enc = dev.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("pass") });
            {
                let tw = queries.as_ref().map(|(qs, _, _)| wgpu::ComputePassTimestampWrites {
                    query_set: qs,
                    beginning_of_pass_write_index: Some(0),
                    end_of_pass_write_index: Some(1),
                });
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("raycast"), timestamp_writes: tw });
                pass.set_pipeline(&gpu.pipeline);
                pass.set_bind_group(0, &bind, &[]);
                let r = params.rect;
                pass.dispatch_workgroups(r.width().div_ceil(8), r.height().div_ceil(8), 1);
            }
            if let Some((qs, resolve, read)) = &queries {
                enc.resolve_query_set(qs, 0..2, resolve, 0);
                enc.copy_buffer_to_buffer(resolve, 0, read, 0, 16);
            }
            let t0 = Instant::now();
            gpu.queue.submit([enc.finish()]);
            gpu.wait()?;
            fence += t0.elapsed().as_secs_f64();
            if let Some((_, _, read)) = &queries {
                let ts = map_read(gpu, read, 16)?;
                let a = u64::from_le_bytes(ts[0..8].try_into().unwrap());
                let z = u64::from_le_bytes(ts[8..16].try_into().unwrap());
                gpu_ns += z.saturating_sub(a) as f64 * gpu.timestamp_period as f64;
            }
            passes += 1;
        }
        let mut enc = dev.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("readback") });
        enc.copy_buffer_to_buffer(&acc, 0, &readback, 0, acc_bytes);
        enc.copy_buffer_to_buffer(&taken, 0, &taken_read, 0, (npix * 4) as u64);
        gpu.queue.submit([enc.finish()]);
        let bytes = map_read(gpu, &readback, acc_bytes as usize)?;
        let out: Vec<f32> = bytes.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
        let counts = map_read(gpu, &taken_read, npix * 4)?;
        self.stats.samples = counts.chunks_exact(4).map(|c| u32::from_le_bytes(c.try_into().unwrap()) as u64).sum();
        taken.destroy();
        taken_read.destroy();
        acc.destroy();
        readback.destroy();
        tfbuf.destroy();
        uniform.destroy();
        let (secs, how) = if queries.is_some() && gpu_ns > 0.0 { (gpu_ns * 1e-9, "timestamp queries") } else { (fence, "completed fence") };
        Ok((out, secs, how, passes))
    }
}

fn map_read(gpu: &Gpu, buf: &wgpu::Buffer, n: usize) -> Result<Vec<u8>> {
    let slice = buf.slice(..n as u64);
    let (tx, rx) = mpsc::channel();
    slice.map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    gpu.wait()?;
    rx.recv()
        .map_err(|e| GpuError::Backend(e.to_string()))?
        .map_err(|e| GpuError::Backend(e.to_string()))?;
    let data = slice.get_mapped_range().map_err(|e| GpuError::Backend(e.to_string()))?.to_vec();
    buf.unmap();
    Ok(data)
}

fn flags_bytes(cl: &Classification) -> Vec<u8> {
    let mut v: Vec<u8> = cl.transparent.iter().flat_map(|&t| (t as u32).to_le_bytes()).collect();
    if v.is_empty() {
        v.extend_from_slice(&[0; 4]);
    }
    v
}

#[allow(clippy::too_many_arguments)]
fn uniform_bytes(
    params: &RenderParams,
    frame: &diaphane_core::scene::camera::RayFrame,
    grid: &Grid,
    region: &Region,
    b: &GpuBrick,
    format: Format,
    manual: bool,
    table: &Table,
    method: u32,
) -> Vec<u8> {
    let mut f: Vec<f32> = Vec::with_capacity(64);
    let v3 = |v: diaphane_core::geom::Vec3| [v.x as f32, v.y as f32, v.z as f32];
    let dt = params.step * grid.min_spacing();
    let e = v3(frame.eye);
    f.extend_from_slice(&[e[0], e[1], e[2], if frame.orthographic { 1.0 } else { 0.0 }]);
    let fw = v3(frame.forward);
    f.extend_from_slice(&[fw[0], fw[1], fw[2], frame.half_w as f32]);
    let rt = v3(frame.right);
    f.extend_from_slice(&[rt[0], rt[1], rt[2], frame.half_h as f32]);
    let up = v3(frame.up);
    f.extend_from_slice(&[up[0], up[1], up[2], dt as f32]);
    let et = params.early_termination.unwrap_or(2.0);
    f.extend_from_slice(&[grid.origin[0] as f32, grid.origin[1] as f32, grid.origin[2] as f32, et]);
    let inv = [1.0 / grid.spacing[0], 1.0 / grid.spacing[1], 1.0 / grid.spacing[2]];
    f.extend_from_slice(&[inv[0] as f32, inv[1] as f32, inv[2] as f32, format.scale()]);
    f.extend_from_slice(&[region.lo[0] as f32, region.lo[1] as f32, region.lo[2] as f32, 0.0]);
    let closed = (region.hi_closed[0] as u32) | ((region.hi_closed[1] as u32) << 1) | ((region.hi_closed[2] as u32) << 2);
    f.extend_from_slice(&[region.hi[0] as f32, region.hi[1] as f32, region.hi[2] as f32, closed as f32]);
    f.extend_from_slice(&[b.stored.lo[0] as f32, b.stored.lo[1] as f32, b.stored.lo[2] as f32, 0.0]);
    let s = b.stored.size();
    f.extend_from_slice(&[s[0] as f32, s[1] as f32, s[2] as f32, (table.len() - 1) as f32]);
    f.extend_from_slice(&[grid.dims[0] as f32, grid.dims[1] as f32, grid.dims[2] as f32, if manual { 1.0 } else { 0.0 }]);
    let sh = params.shading.unwrap_or_default();
    f.extend_from_slice(&[sh.ambient, sh.diffuse, sh.specular, sh.shininess]);
    let shade = params.shading.is_some() && method == 0;
    f.extend_from_slice(&[table.lo as f32, ((table.len() - 1) as f64 / (table.hi - table.lo)) as f32,
        if shade { 1.0 } else { 0.0 }, if params.skipping { 1.0 } else { 0.0 }]);
    f.extend_from_slice(&[(0.5 / grid.spacing[0]) as f32, (0.5 / grid.spacing[1]) as f32, (0.5 / grid.spacing[2]) as f32, 0.0]);
    let mut out: Vec<u8> = f.iter().flat_map(|v| v.to_le_bytes()).collect();
    let r = params.rect;
    let u: [u32; 12] = [
        params.width, params.height, r.x0, r.y0,
        r.width(), r.height(), method, 0,
        b.cells.dims[0] as u32, b.cells.dims[1] as u32, b.cells.dims[2] as u32, b.cells.shift,
    ];
    out.extend(u.iter().flat_map(|v| v.to_le_bytes()));
    out.resize(UNIFORM_BYTES, 0);
    out
}

/// Bytes of the shader's `Params`: 14 vec4<f32> and 3 vec4<u32>.
const UNIFORM_BYTES: usize = 14 * 16 + 3 * 16;

/// Unused-parameter guard for the image rectangle type (re-exported for callers).
pub type ImageRect = Rect;

/// Re-exported so callers can name the data view type.
pub type View<'a, T> = StridedView<'a, T>;

//! The adapter and device: which adapter (by index, for several GPUs per node),
//! the features asked for, the texture formats each voxel type can use, and the
//! compiled pipelines (one per combination of a shader's constants, built on
//! first use and kept).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use diaphane_core::grid::volume::Voxel;

use crate::{GpuError, Result};

/// Texture formats the backend uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Format {
    R8Unorm,
    R16Unorm,
    R16Snorm,
    R32Float,
}

impl Format {
    pub(crate) fn wgpu(self) -> wgpu::TextureFormat {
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
    pub(crate) fn scale(self) -> f32 {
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
    /// The format of a name (`gpu_format=`), or None.
    pub fn from_name(name: &str) -> Option<Format> {
        [Format::R8Unorm, Format::R16Unorm, Format::R16Snorm, Format::R32Float].into_iter().find(|f| f.name() == name)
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
    /// Position in [`adapters`] (the `--gpu-device` number).
    pub index: usize,
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub is_cpu: bool,
    pub max_texture_3d: u32,
    pub float32_filterable: bool,
    pub norm16_filterable: bool,
    /// rgba32float render targets blend (gpu-slices accumulates in float32)
    pub float32_blendable: bool,
    pub timestamps: bool,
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

fn instance() -> wgpu::Instance {
    wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env())
}

/// The adapters in a stable order: discrete GPUs first, then integrated,
/// virtual, other and CPU devices, each group by backend and name (the order a
/// rank's `--gpu-device auto` counts in).
fn ordered_adapters(inst: &wgpu::Instance) -> Vec<wgpu::Adapter> {
    let mut all = pollster::block_on(inst.enumerate_adapters(wgpu::Backends::all()));
    let rank = |t: wgpu::DeviceType| match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    };
    // one entry per physical device: Vulkan is preferred where a device shows
    // through several backends
    all.sort_by_key(|a| {
        let i = a.get_info();
        (rank(i.device_type), i.backend != wgpu::Backend::Vulkan, i.name.clone(), i.device)
    });
    let mut seen = Vec::new();
    all.retain(|a| {
        let i = a.get_info();
        let key = (i.name.clone(), i.vendor, i.device);
        let fresh = !seen.contains(&key);
        seen.push(key);
        fresh
    });
    all
}

/// Names of the adapters there are, in `--gpu-device` order.
pub fn adapters() -> Vec<String> {
    ordered_adapters(&instance())
        .iter()
        .map(|a| {
            let i = a.get_info();
            format!("{} ({:?}, {})", i.name, i.backend, device_type(i.device_type))
        })
        .collect()
}

/// One shader's bind group layout and its compiled pipelines, by the values of
/// their constants (built on first use).
pub(crate) struct Pipelines<K, P> {
    pub module: wgpu::ShaderModule,
    pub layout: wgpu::BindGroupLayout,
    pub pipeline_layout: wgpu::PipelineLayout,
    cache: Mutex<HashMap<K, Arc<P>>>,
}

impl<K: std::hash::Hash + Eq, P> Pipelines<K, P> {
    pub fn new(device: &wgpu::Device, label: &str, source: &str, entries: &[wgpu::BindGroupLayoutEntry]) -> Self {
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(label),
            source: wgpu::ShaderSource::Wgsl(source.into()),
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor { label: Some(label), entries });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(label),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        Pipelines { module, layout, pipeline_layout, cache: Mutex::new(HashMap::new()) }
    }

    /// The pipeline for `key`, compiled by `build` the first time.
    pub fn get(&self, key: K, build: impl FnOnce(&Self) -> P) -> Arc<P> {
        let mut cache = self.cache.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(p) = cache.get(&key) {
            return p.clone();
        }
        let p = Arc::new(build(self));
        cache.insert(key, p.clone());
        p
    }
}

/// A boolean pipeline constant's value.
pub(crate) fn flag(on: bool) -> f64 {
    if on {
        1.0
    } else {
        0.0
    }
}

/// An open GPU device.
pub struct Gpu {
    pub(crate) device: wgpu::Device,
    pub(crate) queue: wgpu::Queue,
    pub summary: AdapterSummary,
    pub(crate) timestamp_period: f32,
    pub(crate) sampler: wgpu::Sampler,
    pub(crate) raycast: crate::raycast::RayPipelines,
    pub(crate) slices: crate::slices::SlicePipelines,
}

impl Gpu {
    /// Open the best adapter (discrete GPUs first).
    pub fn new() -> Result<Gpu> {
        Self::open(None)
    }

    /// Open adapter `index` of [`adapters`], or the first one for None.
    pub fn open(index: Option<usize>) -> Result<Gpu> {
        let inst = instance();
        let list = ordered_adapters(&inst);
        let hint = "install a Vulkan, Metal or DX12 driver; on Linux without a GPU, Mesa's lavapipe: mesa-vulkan-drivers";
        let i = index.unwrap_or(0);
        let adapter = match list.into_iter().nth(i) {
            Some(a) => a,
            None if index.is_none() => return Err(GpuError::NoAdapter(format!("no adapter found ({hint})"))),
            None => {
                let n = adapters().len();
                return Err(GpuError::NoAdapter(format!("GPU device {i} does not exist: there are {n} adapters ({hint})")));
            }
        };
        let info = adapter.get_info();
        let feats = adapter.features();
        let filterable = |f: wgpu::TextureFormat| {
            adapter.get_texture_format_features(f).flags.contains(wgpu::TextureFormatFeatureFlags::FILTERABLE)
        };
        let mut want = wgpu::Features::empty();
        let f32f = feats.contains(wgpu::Features::FLOAT32_FILTERABLE);
        let n16 = feats.contains(wgpu::Features::TEXTURE_FORMAT_16BIT_NORM);
        let ts = feats.contains(wgpu::Features::TIMESTAMP_QUERY);
        let f32b = feats.contains(wgpu::Features::FLOAT32_BLENDABLE);
        for (on, f) in [
            (f32b, wgpu::Features::FLOAT32_BLENDABLE),
            (f32f, wgpu::Features::FLOAT32_FILTERABLE),
            (n16, wgpu::Features::TEXTURE_FORMAT_16BIT_NORM),
            (ts, wgpu::Features::TIMESTAMP_QUERY),
        ] {
            if on {
                want |= f;
            }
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
        device.on_uncaptured_error(Arc::new(|e: wgpu::Error| {
            eprintln!("diaphane: GPU error: {e}");
        }));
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
            index: i,
            name: info.name.clone(),
            backend: format!("{:?}", info.backend),
            device_type: device_type(info.device_type).to_string(),
            is_cpu: info.device_type == wgpu::DeviceType::Cpu,
            max_texture_3d: limits.max_texture_dimension_3d,
            float32_filterable: f32f && filterable(wgpu::TextureFormat::R32Float),
            norm16_filterable: n16 && filterable(wgpu::TextureFormat::R16Unorm),
            float32_blendable: f32b,
            timestamps: ts,
        };
        let timestamp_period = queue.get_timestamp_period();
        let raycast = crate::raycast::pipelines(&device);
        let slices = crate::slices::pipelines(&device);
        Ok(Gpu { device, queue, summary, timestamp_period, sampler, raycast, slices })
    }

    /// The texture format for voxels of type `T` (forced or the best the adapter
    /// filters) and whether the shader must filter by hand.
    pub(crate) fn choose_format<T: GpuVoxel>(&self, force: Option<Format>) -> Result<(Format, bool)> {
        let manual = |f: Format| f == Format::R32Float && !self.summary.float32_filterable;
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
            return Ok((f, manual(f)));
        }
        let f = T::candidates()
            .iter()
            .copied()
            .find(|f| !matches!(f, Format::R16Unorm | Format::R16Snorm) || self.summary.norm16_filterable)
            .unwrap_or(Format::R32Float);
        Ok((f, manual(f)))
    }

    /// Block until all submitted work is done.
    pub(crate) fn wait(&self) -> Result<()> {
        self.device.poll(wgpu::PollType::wait_indefinitely()).map(|_| ()).map_err(|e| GpuError::Backend(e.to_string()))
    }

    /// Block until submission `index` is done.
    pub(crate) fn wait_for(&self, index: wgpu::SubmissionIndex) -> Result<()> {
        self.device
            .poll(wgpu::PollType::Wait { submission_index: Some(index), timeout: None })
            .map(|_| ())
            .map_err(|e| GpuError::Backend(e.to_string()))
    }
}

/// Map `buf[..n]` for reading and copy it out (after the GPU wrote it).
pub(crate) fn map_read(gpu: &Gpu, buf: &wgpu::Buffer, n: u64, out: &mut Vec<u8>) -> Result<()> {
    let slice = buf.slice(..n);
    let (tx, rx) = std::sync::mpsc::channel();
    slice.map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    gpu.wait()?;
    rx.recv().map_err(|e| GpuError::Backend(e.to_string()))?.map_err(|e| GpuError::Backend(e.to_string()))?;
    {
        let data = slice.get_mapped_range().map_err(|e| GpuError::Backend(e.to_string()))?;
        out.clear();
        out.extend_from_slice(&data);
    }
    buf.unmap();
    Ok(())
}

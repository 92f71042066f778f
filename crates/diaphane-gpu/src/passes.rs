//! What the two techniques' frame loops share: the bricks in visibility order,
//! one pass per brick (Ctrl-C checked before it, the brick made resident, its
//! uniform slot written, the common bindings), one pass in flight while the
//! next is prepared, the dispatch time, and the error scopes around a render.

use std::sync::atomic::Ordering;
use std::time::Instant;

use diaphane_core::backend::{Control, RenderParams};
use diaphane_core::grid::kdtree;
use diaphane_core::grid::volume::{Brick, Grid, IndexBox, Region};
use diaphane_core::scene::camera::RayFrame;
use diaphane_core::scene::preint::PreTable;
use diaphane_core::scene::transfer::Table;

use crate::device::{Gpu, GpuVoxel};
use crate::params::{Params, PARAMS_BYTES, SLOT_BYTES};
use crate::{GpuError, GpuVolume, Result};

/// The owned region of brick `owned` as the render sees it (cropped).
pub(crate) fn region_of(grid: &Grid, owned: &IndexBox, params: &RenderParams) -> Region {
    let region = Region::owned_voxels(grid, owned);
    match params.crop {
        Some((lo, hi)) => {
            let to_voxel = |p: [f64; 3]| [0, 1, 2].map(|a| (p[a] - grid.origin[a]) / grid.spacing[a]);
            region.crop(to_voxel(lo), to_voxel(hi))
        }
        None => region,
    }
}

/// Run `f` inside out-of-memory and validation error scopes: a device error
/// becomes this render's error instead of a message on stderr.
pub(crate) fn scoped<R>(gpu: &Gpu, f: impl FnOnce() -> Result<R>) -> Result<R> {
    let oom = gpu.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
    let validation = gpu.device.push_error_scope(wgpu::ErrorFilter::Validation);
    let result = f();
    let errors = [pollster::block_on(validation.pop()), pollster::block_on(oom.pop())];
    if let Some(e) = errors.into_iter().flatten().next() {
        return Err(GpuError::Backend(e.to_string()));
    }
    result
}

/// One render's inputs, as both techniques' frame loops take them.
pub(crate) struct Job<'a, 'b, T: GpuVoxel> {
    pub gpu: &'a Gpu,
    pub cpu: &'a Brick<'b, T>,
    pub table: &'a Table,
    /// the pre-integrated table when `params.preintegrated`
    pub preint: Option<&'a PreTable>,
    pub params: &'a RenderParams,
    pub frame: RayFrame,
    pub control: &'a Control,
}

/// Bindings 0-3 of both techniques' layouts (see [`GpuVolume::common_entries`]).
pub(crate) fn common_layout(visibility: wgpu::ShaderStages) -> [wgpu::BindGroupLayoutEntry; 4] {
    let entry = |binding: u32, ty: wgpu::BindingType| wgpu::BindGroupLayoutEntry { binding, visibility, ty, count: None };
    [
        entry(0, wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Uniform,
            has_dynamic_offset: true,
            min_binding_size: wgpu::BufferSize::new(PARAMS_BYTES as u64),
        }),
        entry(1, wgpu::BindingType::Texture {
            sample_type: wgpu::TextureSampleType::Float { filterable: true },
            view_dimension: wgpu::TextureViewDimension::D3,
            multisampled: false,
        }),
        entry(2, wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering)),
        entry(3, wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Storage { read_only: true },
            has_dynamic_offset: false,
            min_binding_size: None,
        }),
    ]
}

/// Timing and the submission in flight of one frame's passes.
pub(crate) struct PassLoop {
    start: Instant,
    upload_before: f64,
    in_flight: Option<wgpu::SubmissionIndex>,
}

impl PassLoop {
    /// Submit a pass; then wait for the one before it, so that one pass runs
    /// while the next is prepared and Ctrl-C is seen between passes.
    pub fn submit(&mut self, gpu: &Gpu, enc: wgpu::CommandEncoder) -> Result<()> {
        let index = gpu.queue.submit([enc.finish()]);
        if let Some(prev) = self.in_flight.replace(index) {
            gpu.wait_for(prev)?;
        }
        Ok(())
    }
}

impl GpuVolume {
    /// The bricks with something to render, in visibility order, with their regions.
    pub(crate) fn visible_bricks(&self, grid: &Grid, params: &RenderParams) -> Vec<(usize, Region)> {
        let leaves: Vec<_> = self.res.bricks.iter().map(|b| b.leaf.clone()).collect();
        kdtree::visibility_order(&leaves, &params.index_camera(grid.origin), grid)
            .into_iter()
            .map(|bi| (bi, region_of(grid, &self.res.bricks[bi].leaf.owned, params)))
            .filter(|(_, region)| !region.is_empty())
            .collect()
    }

    pub(crate) fn start_passes(&self) -> PassLoop {
        PassLoop { start: Instant::now(), upload_before: self.res.traffic.upload_seconds, in_flight: None }
    }

    /// Before pass `n` over brick `bi`: stop if cancelled, make the brick
    /// resident, write its parameters (as `adjust` leaves them) into uniform slot `n`.
    pub(crate) fn begin_pass<T: GpuVoxel>(
        &mut self,
        job: &Job<'_, '_, T>,
        (n, bi, region): (usize, usize, &Region),
        adjust: impl FnOnce(&mut Params),
    ) -> Result<()> {
        let gpu = job.gpu;
        if job.control.cancel.load(Ordering::Relaxed) {
            gpu.wait()?;
            return Err(GpuError::Cancelled);
        }
        self.res.ensure(gpu, job.cpu, bi, job.table)?;
        let b = &self.res.bricks[bi];
        let mut p = Params::for_pass(job.params, &job.frame, &job.cpu.grid, region, b, self.res.format, job.table, job.preint);
        adjust(&mut p);
        gpu.queue.write_buffer(self.frame.uniform(), n as u64 * SLOT_BYTES, p.as_bytes());
        Ok(())
    }

    /// Bindings 0-3 of both techniques for resident brick `bi`: the uniform
    /// slots, the brick's texture, the sampler, the table.
    pub(crate) fn common_entries<'a>(&'a self, gpu: &'a Gpu, bi: usize) -> [wgpu::BindGroupEntry<'a>; 4] {
        let res = self.res.get(bi);
        [
            wgpu::BindGroupEntry {
                binding: 0,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: self.frame.uniform(),
                    offset: 0,
                    size: wgpu::BufferSize::new(PARAMS_BYTES as u64),
                }),
            },
            wgpu::BindGroupEntry { binding: 1, resource: wgpu::BindingResource::TextureView(&res.view) },
            wgpu::BindGroupEntry { binding: 2, resource: wgpu::BindingResource::Sampler(&gpu.sampler) },
            wgpu::BindGroupEntry { binding: 3, resource: self.frame.table().as_entire_binding() },
        ]
    }

    /// After the last pass (its work waited for): the dispatch time, from the
    /// timestamp queries or else the fence, less the uploads in between.
    pub(crate) fn end_passes(&mut self, gpu: &Gpu, lp: PassLoop, passes: usize) -> Result<()> {
        let fence = lp.start.elapsed().as_secs_f64() - (self.res.traffic.upload_seconds - lp.upload_before);
        let (secs, how) = match self.frame.pass_nanoseconds(gpu, passes)? {
            Some(ns) if ns > 0.0 => (ns * 1e-9, "timestamp queries"),
            _ => (fence.max(0.0), "completed fence"),
        };
        self.stats.gpu_seconds = secs;
        self.stats.dispatch_seconds = secs;
        self.stats.timed_with = how;
        Ok(())
    }
}

//! GPU ray casting (`raycast.wgsl`): the pipelines, one per combination of the
//! shader's constants, and the frame loop of one render — one pass per brick in
//! visibility order, a pass in flight while the next is prepared, Ctrl-C
//! checked between passes, then the read-back of the bounding rectangle of the
//! non-empty pixels only.

use std::sync::Arc;
use std::time::Instant;

use diaphane_core::backend::{Control, RenderParams};
use diaphane_core::grid::volume::{Brick, Grid, Region};
use diaphane_core::image::{PartialData, PartialImage, Rect};
use diaphane_core::scene::methods::Method;
use diaphane_core::scene::preint::PreTable;
use diaphane_core::scene::transfer::Table;

use crate::device::{flag, map_read, Gpu, GpuVoxel, Pipelines};
use crate::frame::{FrameSize, BOUNDS_WORDS};
use crate::params::SLOT_BYTES;
use crate::passes::{common_layout, scoped, Job};
use crate::{GpuStats, GpuVolume, Result};

const SHADER: &str = concat!(include_str!("common.wgsl"), include_str!("raycast.wgsl"));

/// Samples between two macrocell look-ups (measured on lavapipe, scene A of
/// issue 15 at 512²: 1 → 1.83 s, 2 → 1.38 s, 4 → 1.06 s, 8 → 0.92 s).
const BATCH: u32 = 8;
/// Workgroup edge (invocations per axis).
const WG: u32 = 8;

/// The constants of one ray-casting pipeline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(crate) struct Variant {
    method: u32,
    shade: bool,
    skip: bool,
    manual: bool,
    /// gradients from filtered samples (see common.wgsl)
    filtered_gradient: bool,
    /// each ray's lattice shifted by the pixel's jitter offset (DESIGN §6)
    jitter: bool,
    /// pre-integrated segments (DESIGN §6)
    preint: bool,
}

/// The ray caster's bind group layout and compiled pipelines.
pub(crate) type RayPipelines = Pipelines<Variant, wgpu::ComputePipeline>;

pub(crate) fn pipelines(device: &wgpu::Device) -> RayPipelines {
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
    let [e0, e1, e2, e3] = common_layout(wgpu::ShaderStages::COMPUTE);
    let entries = [e0, e1, e2, e3, storage(4, true), storage(5, true), storage(6, false), storage(7, false)];
    Pipelines::new(device, "raycast", SHADER, &entries)
}

fn pipeline(gpu: &Gpu, v: Variant) -> Arc<wgpu::ComputePipeline> {
    gpu.raycast.get(v, |p| {
        let constants = [
            ("METHOD", v.method as f64),
            ("SHADE", flag(v.shade)),
            ("SKIP", flag(v.skip)),
            ("MANUAL", flag(v.manual)),
            ("FILTERED_GRADIENT", flag(v.filtered_gradient)),
            ("JITTER", flag(v.jitter)),
            ("PREINT", flag(v.preint)),
            ("BATCH", BATCH as f64),
            ("WG_X", WG as f64),
            ("WG_Y", WG as f64),
        ];
        gpu.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some("raycast"),
            layout: Some(&p.pipeline_layout),
            module: &p.module,
            entry_point: Some("main"),
            compilation_options: wgpu::PipelineCompilationOptions { constants: &constants, ..Default::default() },
            cache: None,
        })
    })
}

pub(crate) fn method_id(m: Method) -> u32 {
    match m {
        Method::Composite => 0,
        Method::Maximum => 1,
        Method::Minimum => 2,
        Method::Average => 3,
    }
}

/// Elements of memory between the samples of neighbouring rays, for a step of
/// one pixel along `v` (a world direction scaled to a pixel): the ray caster
/// lays its invocations' x along the image direction where this is smaller
/// (lavapipe runs x-neighbours in one SIMD vector, and GPUs' warps are wider
/// along x too), as the CPU renderer's `auto_tile` does for its strips.
fn memory_stride(v: diaphane_core::geom::Vec3, grid: &Grid) -> f64 {
    let [nx, ny, _] = grid.dims;
    let s = grid.spacing;
    (v.x / s[0]).abs() + (v.y / s[1]).abs() * nx as f64 + (v.z / s[2]).abs() * (nx * ny) as f64
}

impl GpuVolume {
    /// Ray-cast `cpu` (the data this GpuVolume was planned for) into `params.rect`.
    pub fn render<T: GpuVoxel>(
        &mut self,
        gpu: &Gpu,
        cpu: &Brick<'_, T>,
        table: &Table,
        preint: Option<&PreTable>,
        params: &RenderParams,
        control: &Control,
    ) -> Result<(PartialImage, GpuStats)> {
        let (frame, mut image) = self.start(cpu, params)?;
        let preint = self.check_preint(cpu, params, preint)?;
        let r = params.rect;
        let passes = self.visible_bricks(&cpu.grid, params);
        if r.area() == 0 || passes.is_empty() {
            return Ok((image, self.end_stats(0)));
        }
        let job = Job { gpu, cpu, table, preint, params, frame, control };
        scoped(gpu, || self.cast(&job, &passes, &mut image))?;
        Ok((image, self.end_stats(passes.len())))
    }

    fn cast<T: GpuVoxel>(&mut self, job: &Job<'_, '_, T>, passes: &[(usize, Region)], image: &mut PartialImage) -> Result<()> {
        let Job { gpu, cpu, table, preint, params, .. } = *job;
        let frame = &job.frame;
        let r = params.rect;
        let (rw, rh) = (r.width(), r.height());
        let pixel = |v: diaphane_core::geom::Vec3, n: u32| v * (2.0 / n as f64);
        let transpose = memory_stride(pixel(frame.up, params.height) * frame.half_h, &cpu.grid)
            < memory_stride(pixel(frame.right, params.width) * frame.half_w, &cpu.grid);
        let (dx, dy) = if transpose { (rh.div_ceil(WG), rw.div_ceil(WG)) } else { (rw.div_ceil(WG), rh.div_ceil(WG)) };
        let npix = r.area();
        let entries = crate::frame::table_entries(table, preint).len();
        let size = FrameSize { pixels: npix, rows: dy as usize, passes: passes.len(), entries };
        self.frame.prepare(gpu, &mut self.res, size)?;
        self.frame.upload_table(gpu, table, preint);
        let variant = Variant {
            method: method_id(params.method),
            shade: params.shading.is_some() && params.method == Method::Composite,
            skip: params.skipping,
            manual: self.manual,
            filtered_gradient: self.filtered_gradient(),
            jitter: params.jitter,
            preint: preint.is_some(),
        };
        let pipeline = pipeline(gpu, variant);
        let mut lp = self.start_passes();
        for (n, (bi, region)) in passes.iter().enumerate() {
            let bi = *bi;
            self.begin_pass(job, (n, bi, region), |p| p.transpose = transpose as u32)?;
            let generation = self.frame.generation;
            if !matches!(&self.res.get(bi).bind, Some((g, _)) if *g == generation) {
                let res = self.res.get(bi);
                let [e0, e1, e2, e3] = self.common_entries(gpu, bi);
                let bind = gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("raycast"),
                    layout: &gpu.raycast.layout,
                    entries: &[
                        e0,
                        e1,
                        e2,
                        e3,
                        wgpu::BindGroupEntry { binding: 4, resource: res.climb.as_entire_binding() },
                        wgpu::BindGroupEntry { binding: 5, resource: res.minmax.as_entire_binding() },
                        wgpu::BindGroupEntry { binding: 6, resource: self.frame.acc().as_entire_binding() },
                        wgpu::BindGroupEntry { binding: 7, resource: self.frame.counters().as_entire_binding() },
                    ],
                });
                self.res.get_mut(bi).bind = Some((generation, bind));
            }
            let Some((_, bind)) = &self.res.get(bi).bind else { unreachable!("bind group set above") };
            let mut enc = gpu.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("pass") });
            if n == 0 {
                enc.clear_buffer(self.frame.acc(), 0, Some(npix as u64 * 16));
                enc.clear_buffer(self.frame.counters(), 0, Some(((BOUNDS_WORDS + dy as usize) * 4) as u64));
            }
            {
                let tw = self.frame.query_set().map(|qs| wgpu::ComputePassTimestampWrites {
                    query_set: qs,
                    beginning_of_pass_write_index: Some(2 * n as u32),
                    end_of_pass_write_index: Some(2 * n as u32 + 1),
                });
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("raycast"), timestamp_writes: tw });
                pass.set_pipeline(&pipeline);
                pass.set_bind_group(0, bind, &[(n as u64 * SLOT_BYTES) as u32]);
                pass.dispatch_workgroups(dx, dy, 1);
            }
            lp.submit(gpu, enc)?;
        }
        let mut enc = gpu.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("counters") });
        let counter_bytes = ((BOUNDS_WORDS + dy as usize) * 4) as u64;
        enc.copy_buffer_to_buffer(self.frame.counters(), 0, self.frame.counters_read(), 0, counter_bytes);
        self.frame.resolve_timestamps(&mut enc, passes.len());
        gpu.queue.submit([enc.finish()]);
        let mut counters = std::mem::take(&mut self.frame.host_counters);
        map_read(gpu, self.frame.counters_read(), counter_bytes, &mut counters)?;
        self.end_passes(gpu, lp, passes.len())?;
        let word = |i: usize| u32::from_le_bytes(counters[i * 4..i * 4 + 4].try_into().expect("4 bytes"));
        self.stats.samples = (0..dy as usize).map(|row| word(BOUNDS_WORDS + row) as u64).sum();
        let bounds = [!word(0), !word(1), word(2), word(3)];
        self.frame.host_counters = counters;
        let t_read = Instant::now();
        if bounds[2] != 0 {
            self.read_rect(gpu, image, bounds)?;
        }
        self.stats.readback_seconds = t_read.elapsed().as_secs_f64();
        Ok(())
    }

    /// Read back the pixels of `[x0, x1) × [y0, y1)` (rectangle coordinates)
    /// into `image`, and set its bounding rectangle.
    fn read_rect(&mut self, gpu: &Gpu, image: &mut PartialImage, [x0, y0, x1, y1]: [u32; 4]) -> Result<()> {
        let rw = image.rect.width() as u64;
        let (bw, bh) = ((x1 - x0) as u64, (y1 - y0) as u64);
        let mut enc = gpu.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("readback") });
        if bw == rw {
            enc.copy_buffer_to_buffer(self.frame.acc(), y0 as u64 * rw * 16, self.frame.readback(), 0, bh * rw * 16);
        } else {
            for y in 0..bh {
                let src = ((y0 as u64 + y) * rw + x0 as u64) * 16;
                enc.copy_buffer_to_buffer(self.frame.acc(), src, self.frame.readback(), y * bw * 16, bw * 16);
            }
        }
        gpu.queue.submit([enc.finish()]);
        let mut host = std::mem::take(&mut self.frame.host);
        map_read(gpu, self.frame.readback(), bw * bh * 16, &mut host)?;
        let f = |i: usize| f32::from_le_bytes(host[i * 4..i * 4 + 4].try_into().expect("4 bytes"));
        let (rw, bw) = (rw as usize, bw as usize);
        match &mut image.data {
            PartialData::Color(c) => {
                for y in 0..bh as usize {
                    let dst = ((y0 as usize + y) * rw + x0 as usize) * 4;
                    for (i, d) in c[dst..dst + bw * 4].iter_mut().enumerate() {
                        *d = f(y * bw * 4 + i);
                    }
                }
            }
            PartialData::Scalar { value, count } => {
                for y in 0..bh as usize {
                    for x in 0..bw {
                        let src = (y * bw + x) * 4;
                        let n = f(src + 1) as u32;
                        if n > 0 {
                            let dst = (y0 as usize + y) * rw + x0 as usize + x;
                            value[dst] = f(src);
                            count[dst] = n;
                        }
                    }
                }
            }
        }
        self.frame.host = host;
        let o = image.rect;
        image.bbox = Some(Rect::new(o.x0 + x0, o.y0 + y0, o.x0 + x1, o.y0 + y1));
        Ok(())
    }
}

//! `renderer="gpu-slices"`: view-aligned texture slicing in a render pipeline
//! (`slices.wgsl`), on the ray caster's bricks, table and uniform block.  The
//! planes' polygons are cut on the CPU each frame (a plane through a box is a
//! convex polygon of at most six corners), written into a vertex buffer kept
//! from frame to frame, and drawn brick by brick in visibility order, one
//! render pass per brick so that Ctrl-C stops between bricks and a brick may be
//! evicted for the next.

use std::sync::Arc;
use std::time::Instant;

use diaphane_core::backend::{Control, RenderParams};
use diaphane_core::geom::Vec3;
use diaphane_core::grid::volume::{Brick, Grid, Region};
use diaphane_core::image::{PartialData, PartialImage};
use diaphane_core::scene::camera::RayFrame;
use diaphane_core::scene::methods::Method;
use diaphane_core::scene::transfer::Table;

use crate::device::{flag, map_read, Gpu, GpuVoxel, Pipelines};
use crate::frame::{fit, Sized};
use crate::params::SLOT_BYTES;
use crate::passes::{common_layout, scoped, Job};
use crate::raycast::method_id;
use crate::{GpuStats, GpuVolume, Result};

const SHADER: &str = concat!(include_str!("common.wgsl"), include_str!("slices.wgsl"));

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(crate) struct Variant {
    method: u32,
    shade: bool,
    manual: bool,
    /// gradients from filtered samples (see common.wgsl)
    filtered_gradient: bool,
    target: wgpu::TextureFormat,
}

/// The slicer's bind group layout and compiled pipelines.
pub(crate) type SlicePipelines = Pipelines<Variant, wgpu::RenderPipeline>;

pub(crate) fn pipelines(device: &wgpu::Device) -> SlicePipelines {
    Pipelines::new(device, "slices", SHADER, &common_layout(wgpu::ShaderStages::VERTEX_FRAGMENT))
}

fn blend(method: u32) -> wgpu::BlendState {
    use wgpu::{BlendComponent as C, BlendFactor as F, BlendOperation as O};
    let one = |operation| C { src_factor: F::One, dst_factor: F::One, operation };
    match method {
        // front to back, under what is there: dst += (1 - dst.a) * src
        0 => {
            let under = C { src_factor: F::OneMinusDstAlpha, dst_factor: F::One, operation: O::Add };
            wgpu::BlendState { color: under, alpha: under }
        }
        1 => wgpu::BlendState { color: one(O::Max), alpha: one(O::Add) },
        2 => wgpu::BlendState { color: one(O::Min), alpha: one(O::Add) },
        _ => wgpu::BlendState { color: one(O::Add), alpha: one(O::Add) },
    }
}

fn pipeline(gpu: &Gpu, v: Variant) -> Arc<wgpu::RenderPipeline> {
    gpu.slices.get(v, |p| {
        let vs_constants = [("MANUAL", flag(v.manual)), ("FILTERED_GRADIENT", flag(v.filtered_gradient))];
        let fs_constants = [
            ("METHOD", v.method as f64),
            ("SHADE", flag(v.shade)),
            ("MANUAL", flag(v.manual)),
            ("FILTERED_GRADIENT", flag(v.filtered_gradient)),
        ];
        let attributes = [wgpu::VertexAttribute { format: wgpu::VertexFormat::Float32x4, offset: 0, shader_location: 0 }];
        gpu.device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("slices"),
            layout: Some(&p.pipeline_layout),
            vertex: wgpu::VertexState {
                module: &p.module,
                entry_point: Some("vs"),
                compilation_options: wgpu::PipelineCompilationOptions { constants: &vs_constants, ..Default::default() },
                buffers: &[Some(wgpu::VertexBufferLayout {
                    array_stride: 16,
                    step_mode: wgpu::VertexStepMode::Vertex,
                    attributes: &attributes,
                })],
            },
            primitive: wgpu::PrimitiveState::default(),
            depth_stencil: None,
            multisample: wgpu::MultisampleState::default(),
            fragment: Some(wgpu::FragmentState {
                module: &p.module,
                entry_point: Some("fs"),
                compilation_options: wgpu::PipelineCompilationOptions { constants: &fs_constants, ..Default::default() },
                targets: &[Some(wgpu::ColorTargetState {
                    format: v.target,
                    blend: Some(blend(v.method)),
                    write_mask: wgpu::ColorWrites::ALL,
                })],
            }),
            multiview_mask: None,
            cache: None,
        })
    })
}

/// The slicer's buffers, kept from frame to frame like the ray caster's.
#[derive(Default)]
pub(crate) struct SliceState {
    target: Option<(wgpu::Texture, wgpu::TextureView, [u32; 2], wgpu::TextureFormat, u64)>,
    readback: Option<Sized>,
    vertices: Option<Sized>,
    host_vertices: Vec<[f32; 4]>,
    host: Vec<u8>,
    allocations: u64,
}

impl SliceState {
    pub fn allocations(&self) -> u64 {
        self.allocations
    }
}

/// The world-space corners of a region (voxel coordinates), grown by half a
/// voxel: every owned point is inside, and the fragment test trims the rest.
fn corners(grid: &Grid, region: &Region) -> [Vec3; 8] {
    let w = |a: usize, v: f64| grid.origin[a] + v * grid.spacing[a];
    let lo = [0, 1, 2].map(|a| w(a, region.lo[a] - 0.5));
    let hi = [0, 1, 2].map(|a| w(a, region.hi[a] + 0.5));
    let mut out = [Vec3::default(); 8];
    for (n, c) in out.iter_mut().enumerate() {
        let pick = |a: usize| if n >> a & 1 == 1 { hi[a] } else { lo[a] };
        *c = Vec3::from_array([pick(0), pick(1), pick(2)]);
    }
    out
}

const EDGES: [(usize, usize); 12] =
    [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)];

/// Triangles (world points, plane index in w) of the global planes through the
/// box `c`, front to back; returns the projected area of the polygons in pixels.
fn cut_planes(frame: &RayFrame, c: &[Vec3; 8], dt: f64, out: &mut Vec<[f32; 4]>) -> f64 {
    let depth = c.map(|p| (p - frame.eye).dot(frame.forward));
    let (dmin, dmax) = depth.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &d| (a.min(d), b.max(d)));
    let first = if frame.orthographic { 0.0 } else { 1.0 };
    let j0 = (dmin / dt).ceil().max(first) as u64;
    let j1 = (dmax / dt).floor();
    if j1 < j0 as f64 {
        return 0.0;
    }
    let px = |p: Vec3| {
        let v = p - frame.eye;
        let z = if frame.orthographic { 1.0 } else { v.dot(frame.forward) };
        let x = v.dot(frame.right) / (z * frame.half_w) * 0.5 * frame.width as f64;
        let y = v.dot(frame.up) / (z * frame.half_h) * 0.5 * frame.height as f64;
        (x, y)
    };
    let mut area = 0.0;
    let mut poly: Vec<(f64, Vec3)> = Vec::with_capacity(6);
    for j in j0..=j1 as u64 {
        let d = j as f64 * dt;
        poly.clear();
        for (a, b) in EDGES {
            let (da, db) = (depth[a] - d, depth[b] - d);
            if (da <= 0.0 && db >= 0.0 || da >= 0.0 && db <= 0.0) && da != db {
                poly.push((0.0, c[a] + (c[b] - c[a]) * (da / (da - db))));
            }
        }
        if poly.len() < 3 {
            continue;
        }
        let centre = poly.iter().fold(Vec3::default(), |s, p| s + p.1) * (1.0 / poly.len() as f64);
        for p in poly.iter_mut() {
            let v = p.1 - centre;
            p.0 = v.dot(frame.up).atan2(v.dot(frame.right));
        }
        poly.sort_by(|a, b| a.0.total_cmp(&b.0));
        let wpt = |p: Vec3| [p.x as f32, p.y as f32, p.z as f32, j as f32];
        for i in 1..poly.len() - 1 {
            let (a, b, e) = (poly[0].1, poly[i].1, poly[i + 1].1);
            out.extend_from_slice(&[wpt(a), wpt(b), wpt(e)]);
            let ((ax, ay), (bx, by), (ex, ey)) = (px(a), px(b), px(e));
            area += 0.5 * ((bx - ax) * (ey - ay) - (ex - ax) * (by - ay)).abs();
        }
    }
    area
}

impl GpuVolume {
    /// Slice `cpu` (the data this GpuVolume was planned for) into `params.rect`.
    pub fn render_slices<T: GpuVoxel>(
        &mut self,
        gpu: &Gpu,
        cpu: &Brick<'_, T>,
        table: &Table,
        params: &RenderParams,
        control: &Control,
    ) -> Result<(PartialImage, GpuStats)> {
        let (frame, mut image) = self.start(cpu, params)?;
        if params.preintegrated {
            return Err(crate::GpuError::Invalid(
                "gpu-slices does not pre-integrate (its planes are not the rays' lattice); use renderer='gpu'".into(),
            ));
        }
        let r = params.rect;
        let grid = cpu.grid;
        let dt = params.step * grid.min_spacing();
        // the polygons of every brick, front to back
        self.slices.host_vertices.clear();
        let mut passes = Vec::new();
        let mut fragments = 0.0;
        for (bi, region) in self.visible_bricks(&grid, params) {
            let start = self.slices.host_vertices.len();
            fragments += cut_planes(&frame, &corners(&grid, &region), dt, &mut self.slices.host_vertices);
            let end = self.slices.host_vertices.len();
            if end > start {
                passes.push((bi, region, start as u32..end as u32));
            }
        }
        if r.area() == 0 || passes.is_empty() {
            return Ok((image, self.end_stats(0)));
        }
        let job = Job { gpu, cpu, table, preint: None, params, frame, control };
        scoped(gpu, || self.slice(&job, &passes, &mut image))?;
        self.stats.samples = fragments as u64;
        Ok((image, self.end_stats(passes.len())))
    }

    fn slice<T: GpuVoxel>(
        &mut self,
        job: &Job<'_, '_, T>,
        passes: &[(usize, Region, std::ops::Range<u32>)],
        image: &mut PartialImage,
    ) -> Result<()> {
        let Job { gpu, table, params, .. } = *job;
        use wgpu::BufferUsages as U;
        let r = params.rect;
        let (rw, rh) = (r.width(), r.height());
        let target_format =
            if gpu.summary.float32_blendable { wgpu::TextureFormat::Rgba32Float } else { wgpu::TextureFormat::Rgba16Float };
        let texel = if gpu.summary.float32_blendable { 16 } else { 8 };
        self.frame.prepare_common(gpu, &mut self.res, passes.len(), table.len())?;
        self.frame.upload_table(gpu, table, None);
        let st = &mut self.slices;
        // one brick's planes at a time: the buffer holds the largest brick's
        let nv = passes.iter().map(|(_, _, r)| (r.end - r.start) as usize).max().unwrap_or(0);
        if fit(gpu, &mut self.res, &mut st.vertices, "planes", nv, 16, 0, U::VERTEX | U::COPY_DST)? {
            st.allocations += 1;
        }
        let row = (rw as u64 * texel).next_multiple_of(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT as u64);
        if fit(gpu, &mut self.res, &mut st.readback, "slices readback", rh as usize, row, 0, U::MAP_READ | U::COPY_DST)? {
            st.allocations += 1;
        }
        if !matches!(&st.target, Some((_, _, s, f, _)) if *s == [rw, rh] && *f == target_format) {
            if let Some((t, _, _, _, bytes)) = st.target.take() {
                t.destroy();
                self.res.release(bytes);
            }
            let bytes = rw as u64 * rh as u64 * texel;
            self.res.evict_for(gpu, bytes, None)?;
            self.res.account(bytes)?;
            let t = gpu.device.create_texture(&wgpu::TextureDescriptor {
                label: Some("slices target"),
                size: wgpu::Extent3d { width: rw, height: rh, depth_or_array_layers: 1 },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format: target_format,
                usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
                view_formats: &[],
            });
            let view = t.create_view(&wgpu::TextureViewDescriptor::default());
            st.target = Some((t, view, [rw, rh], target_format, bytes));
            st.allocations += 1;
        }
        let method = method_id(params.method);
        let variant = Variant {
            method,
            shade: params.shading.is_some() && params.method == Method::Composite,
            manual: self.manual,
            filtered_gradient: self.filtered_gradient(),
            target: target_format,
        };
        let pipeline = pipeline(gpu, variant);
        let clear = match params.method {
            Method::Maximum => wgpu::Color { r: -(f32::MAX as f64), g: 0.0, b: 0.0, a: 0.0 },
            Method::Minimum => wgpu::Color { r: f32::MAX as f64, g: 0.0, b: 0.0, a: 0.0 },
            _ => wgpu::Color::TRANSPARENT,
        };
        let mut lp = self.start_passes();
        for (n, (bi, region, range)) in passes.iter().enumerate() {
            let bi = *bi;
            self.begin_pass(job, (n, bi, region), |_| ())?;
            let generation = self.frame.generation;
            if !matches!(&self.res.get(bi).slice_bind, Some((g, _)) if *g == generation) {
                let bind = gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("slices"),
                    layout: &gpu.slices.layout,
                    entries: &self.common_entries(gpu, bi),
                });
                self.res.get_mut(bi).slice_bind = Some((generation, bind));
            }
            let Some((_, bind)) = &self.res.get(bi).slice_bind else { unreachable!("bind group set above") };
            let (_, view, _, _, _) = self.slices.target.as_ref().expect("made above");
            let vbuf = &self.slices.vertices.as_ref().expect("fitted").buffer;
            // queue order: this write lands after the previous pass has drawn
            let verts = &self.slices.host_vertices[range.start as usize..range.end as usize];
            let bytes: Vec<u8> = verts.iter().flat_map(|v| v.iter().flat_map(|x| x.to_le_bytes())).collect();
            gpu.queue.write_buffer(vbuf, 0, &bytes);
            let mut enc = gpu.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("slices") });
            {
                let tw = self.frame.query_set().map(|qs| wgpu::RenderPassTimestampWrites {
                    query_set: qs,
                    beginning_of_pass_write_index: Some(2 * n as u32),
                    end_of_pass_write_index: Some(2 * n as u32 + 1),
                });
                let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                    label: Some("slices"),
                    color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                        view,
                        depth_slice: None,
                        resolve_target: None,
                        ops: wgpu::Operations {
                            load: if n == 0 { wgpu::LoadOp::Clear(clear) } else { wgpu::LoadOp::Load },
                            store: wgpu::StoreOp::Store,
                        },
                    })],
                    depth_stencil_attachment: None,
                    timestamp_writes: tw,
                    occlusion_query_set: None,
                    multiview_mask: None,
                });
                pass.set_pipeline(&pipeline);
                pass.set_bind_group(0, bind, &[(n as u64 * SLOT_BYTES) as u32]);
                pass.set_vertex_buffer(0, vbuf.slice(..));
                pass.draw(0..range.end - range.start, 0..1);
            }
            lp.submit(gpu, enc)?;
        }
        let st = &mut self.slices;
        let (target, _, _, _, _) = st.target.as_ref().expect("made above");
        let readback = &st.readback.as_ref().expect("fitted").buffer;
        let mut enc = gpu.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("slices readback") });
        self.frame.resolve_timestamps(&mut enc, passes.len());
        enc.copy_texture_to_buffer(
            wgpu::TexelCopyTextureInfo { texture: target, mip_level: 0, origin: wgpu::Origin3d::ZERO, aspect: wgpu::TextureAspect::All },
            wgpu::TexelCopyBufferInfo {
                buffer: readback,
                layout: wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some(row as u32), rows_per_image: Some(rh) },
            },
            wgpu::Extent3d { width: rw, height: rh, depth_or_array_layers: 1 },
        );
        gpu.queue.submit([enc.finish()]);
        gpu.wait()?;
        self.end_passes(gpu, lp, passes.len())?;
        let t_read = Instant::now();
        let st = &mut self.slices;
        let readback = &st.readback.as_ref().expect("fitted").buffer;
        map_read(gpu, readback, row * rh as u64, &mut st.host)?;
        let host = &st.host;
        let f = |i: usize| -> f32 {
            if texel == 16 {
                f32::from_le_bytes(host[i * 4..i * 4 + 4].try_into().expect("4 bytes"))
            } else {
                f16_to_f32(u16::from_le_bytes(host[i * 2..i * 2 + 2].try_into().expect("2 bytes")))
            }
        };
        let per_row = (row / (texel / 4)) as usize; // channels per padded row
        let (rw, rh) = (rw as usize, rh as usize);
        match &mut image.data {
            PartialData::Color(c) => {
                for y in 0..rh {
                    for i in 0..rw * 4 {
                        c[y * rw * 4 + i] = f(y * per_row + i);
                    }
                }
            }
            PartialData::Scalar { value, count } => {
                for y in 0..rh {
                    for x in 0..rw {
                        let n = f(y * per_row + x * 4 + 3) as u32;
                        if n > 0 {
                            value[y * rw + x] = f(y * per_row + x * 4);
                            count[y * rw + x] = n;
                        }
                    }
                }
            }
        }
        image.update_bbox();
        self.stats.readback_seconds = t_read.elapsed().as_secs_f64();
        Ok(())
    }
}

/// An IEEE half to f32 (the rgba16float target where rgba32float cannot blend).
fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h >> 15) as u32) << 31;
    let exp = ((h >> 10) & 0x1f) as u32;
    let man = (h & 0x3ff) as u32;
    let bits = match exp {
        0 if man == 0 => sign,
        0 => {
            // subnormal: normalise
            let shift = man.leading_zeros() - 21;
            sign | ((113 - shift) << 23) | (((man << shift) & 0x3ff) << 13)
        }
        31 => sign | 0x7f80_0000 | (man << 13),
        _ => sign | ((exp + 112) << 23) | (man << 13),
    };
    f32::from_bits(bits)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn halves_convert_exactly() {
        for (h, f) in [(0x3c00u16, 1.0f32), (0xc000, -2.0), (0x3555, 0.333_251_95), (0x0001, 5.960_464_5e-8), (0x7bff, 65504.0)] {
            assert_eq!(f16_to_f32(h), f, "{h:#x}");
        }
        assert!(f16_to_f32(0x7e00).is_nan());
    }
}

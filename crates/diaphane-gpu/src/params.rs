//! The ray caster's uniform block: one `#[repr(C)]` struct whose fields mirror
//! `struct Params` in `common.wgsl` one for one (a `[f32; 3]` followed by a
//! 4-byte scalar fills the 16 bytes of a WGSL `vec3` and its neighbour), and
//! how it is filled for one pass (one brick) of a render.

use diaphane_core::backend::RenderParams;
use diaphane_core::cpu::clip::{voxel_planes, MAX_CLIP_PLANES};
use diaphane_core::grid::volume::{Grid, Region};
use diaphane_core::scene::camera::RayFrame;
use diaphane_core::scene::preint::PreTable;
use diaphane_core::scene::transfer::Table;

use crate::device::Format;
use crate::residency::GpuBrick;

/// Uniform parameters of one ray-casting pass.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Params {
    pub eye: [f32; 3],
    pub half_w: f32,
    pub forward: [f32; 3],
    pub half_h: f32,
    pub right: [f32; 3],
    /// lattice step, world units
    pub dt: f32,
    pub up: [f32; 3],
    /// early-termination opacity (above 1: off)
    pub threshold: f32,
    pub origin: [f32; 3],
    /// data value = texel * value_scale + value_offset
    pub value_scale: f32,
    pub inv_spacing: [f32; 3],
    pub value_offset: f32,
    /// owned region, voxel coordinates
    pub region_lo: [f32; 3],
    pub table_lo: f32,
    pub region_hi: [f32; 3],
    /// table entries per data unit
    pub table_scale: f32,
    /// global voxel index of texel 0
    pub stored_lo: [f32; 3],
    /// table entries - 1
    pub table_last: f32,
    pub tex_size: [f32; 3],
    /// closed high faces of the region: x | y << 1 | z << 2
    pub closed: u32,
    /// the domain's voxels per axis
    pub dims: [f32; 3],
    /// macrocell edge in voxel cells, as a shift
    pub cell_shift: u32,
    /// 0.5 / spacing (central differences)
    pub grad_scale: [f32; 3],
    pub orthographic: u32,
    /// ambient, diffuse, specular, shininess
    pub shading: [f32; 4],
    /// macrocells per axis
    pub cells: [u32; 3],
    /// 1: invocation x runs along the image's y (the workgroup shape of the view)
    pub transpose: u32,
    pub image: [u32; 2],
    pub rect_origin: [u32; 2],
    pub rect_size: [u32; 2],
    /// clip planes in use (the first `clip_count` rows of `clip`)
    pub clip_count: u32,
    pub pad1: u32,
    /// clip planes in voxel coordinates: `u` is kept when `xyz · u + w >= 0`
    /// (the CPU's `VoxelPlane`, DESIGN §6)
    pub clip: [[f32; 4]; MAX_CLIP_PLANES],
    /// pre-integrated table (after the 1D table in the table buffer): the
    /// value of entry 0, entries per data unit, entries per axis
    pub pre_lo: f32,
    pub pre_scale: f32,
    pub pre_n: u32,
    /// where the 1D table's prefix counts of non-zero opacity start
    pub nz_base: u32,
}

/// Bytes of [`Params`]: 23 rows of 16 bytes, checked at compile time against
/// the struct (no padding can hide between 4-byte fields laid out in rows).
pub const PARAMS_BYTES: usize = 23 * 16;
const _: () = assert!(std::mem::size_of::<Params>() == PARAMS_BYTES);

/// Slot stride of the per-pass uniform buffer (dynamic offsets must be
/// multiples of the device's uniform offset alignment, at most 256).
pub const SLOT_BYTES: u64 = 512;
const _: () = assert!(PARAMS_BYTES as u64 <= SLOT_BYTES);

impl Params {
    /// The struct as the bytes the shader reads.
    pub fn as_bytes(&self) -> &[u8] {
        // SAFETY: Params is #[repr(C)], made only of 4-byte f32/u32 fields (and
        // arrays of them), so it has no padding (size asserted above) and every
        // byte is initialised; u8 has no alignment requirement.
        unsafe { std::slice::from_raw_parts((self as *const Params).cast::<u8>(), PARAMS_BYTES) }
    }

    /// The parameters of the pass over brick `b` (owned region `region`).
    #[allow(clippy::too_many_arguments)]
    pub fn for_pass(
        params: &RenderParams,
        frame: &RayFrame,
        grid: &Grid,
        region: &Region,
        b: &GpuBrick,
        format: Format,
        table: &Table,
        preint: Option<&PreTable>,
    ) -> Params {
        let v3 = |v: diaphane_core::geom::Vec3| [v.x as f32, v.y as f32, v.z as f32];
        let f3 = |v: [f64; 3]| [v[0] as f32, v[1] as f32, v[2] as f32];
        let u3 = |v: [usize; 3]| [v[0] as f32, v[1] as f32, v[2] as f32];
        let sh = params.shading.unwrap_or_default();
        let r = params.rect;
        let s = grid.spacing;
        // checked when the render started (GpuVolume::start)
        let planes = voxel_planes(params, grid).unwrap_or_default();
        let mut clip = [[0.0f32; 4]; MAX_CLIP_PLANES];
        for (row, plane) in clip.iter_mut().zip(&planes) {
            let (m, c) = plane.coefficients();
            *row = [m[0] as f32, m[1] as f32, m[2] as f32, c as f32];
        }
        Params {
            eye: v3(frame.eye),
            half_w: frame.half_w as f32,
            forward: v3(frame.forward),
            half_h: frame.half_h as f32,
            right: v3(frame.right),
            dt: (params.step * grid.min_spacing()) as f32,
            up: v3(frame.up),
            threshold: params.early_termination.unwrap_or(2.0),
            origin: f3(grid.origin),
            value_scale: format.scale(),
            inv_spacing: f3([1.0 / s[0], 1.0 / s[1], 1.0 / s[2]]),
            value_offset: 0.0,
            region_lo: f3(region.lo),
            table_lo: table.lo as f32,
            region_hi: f3(region.hi),
            table_scale: ((table.len() - 1) as f64 / (table.hi - table.lo)) as f32,
            stored_lo: u3(b.stored.lo),
            table_last: (table.len() - 1) as f32,
            tex_size: u3(b.stored.size()),
            closed: (region.hi_closed[0] as u32) | ((region.hi_closed[1] as u32) << 1) | ((region.hi_closed[2] as u32) << 2),
            dims: u3(grid.dims),
            cell_shift: b.cells.shift,
            grad_scale: f3([0.5 / s[0], 0.5 / s[1], 0.5 / s[2]]),
            orthographic: frame.orthographic as u32,
            shading: [sh.ambient, sh.diffuse, sh.specular, sh.shininess],
            cells: [b.cells.dims[0] as u32, b.cells.dims[1] as u32, b.cells.dims[2] as u32],
            transpose: 0,
            image: [params.width, params.height],
            rect_origin: [r.x0, r.y0],
            rect_size: [r.width(), r.height()],
            clip_count: planes.len() as u32,
            pad1: 0,
            clip,
            pre_lo: preint.map_or(0.0, |p| p.axis().0),
            pre_scale: preint.map_or(0.0, |p| p.axis().1),
            pre_n: preint.map_or(0, |p| p.len() as u32),
            nz_base: preint.map_or(0, |p| (table.len() + p.len() * p.len()) as u32),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Field offsets the WGSL struct has (WGSL uniform layout rules).
    #[test]
    fn offsets_match_the_wgsl_layout() {
        let p = Params::default();
        let base = &p as *const Params as usize;
        let off = |f: *const u8| f as usize - base;
        assert_eq!(off(&p.half_w as *const f32 as *const u8), 12);
        assert_eq!(off(&p.threshold as *const f32 as *const u8), 3 * 16 + 12);
        assert_eq!(off(&p.closed as *const u32 as *const u8), 9 * 16 + 12);
        assert_eq!(off(p.shading.as_ptr() as *const u8), 12 * 16);
        assert_eq!(off(p.cells.as_ptr() as *const u8), 13 * 16);
        assert_eq!(off(p.image.as_ptr() as *const u8), 14 * 16);
        assert_eq!(off(p.rect_origin.as_ptr() as *const u8), 14 * 16 + 8);
        assert_eq!(off(p.rect_size.as_ptr() as *const u8), 15 * 16);
        assert_eq!(off(&p.clip_count as *const u32 as *const u8), 15 * 16 + 8);
        assert_eq!(off(p.clip.as_ptr() as *const u8), 16 * 16);
        assert_eq!(off(&p.pre_lo as *const f32 as *const u8), 22 * 16);
        assert_eq!(off(&p.nz_base as *const u32 as *const u8), 22 * 16 + 12);
    }

    /// `l` without what its `<...>` hold (`array<vec4<f32>, 6>` has a comma).
    fn without_generics(l: &str) -> String {
        let mut depth = 0;
        l.chars()
            .filter(|&c| {
                depth += (c == '<') as i32;
                let keep = depth == 0;
                depth -= (c == '>') as i32;
                keep
            })
            .collect()
    }

    /// The WGSL source declares the same fields in the same order.
    #[test]
    fn wgsl_declares_the_same_fields() {
        let src = include_str!("common.wgsl");
        let start = src.find("struct Params {").expect("struct Params in common.wgsl");
        let body = &src[start..start + src[start..].find("};").expect("end of struct")];
        let names: Vec<String> = body
            .lines()
            .skip(1)
            .map(|l| without_generics(l.split("//").next().unwrap_or("")))
            .collect::<Vec<String>>();
        let names: Vec<&str> = names
            .iter()
            .flat_map(|l| l.split(','))
            .filter_map(|f| f.split(':').next().map(str::trim))
            .filter(|n| !n.is_empty())
            .collect();
        let rust = [
            "eye", "half_w", "forward", "half_h", "right", "dt", "up", "threshold", "origin", "value_scale",
            "inv_spacing", "value_offset", "region_lo", "table_lo", "region_hi", "table_scale", "stored_lo",
            "table_last", "tex_size", "closed", "dims", "cell_shift", "grad_scale", "orthographic", "shading",
            "cells", "transpose", "image", "rect_origin", "rect_size", "clip_count", "pad1", "clip", "pre_lo",
            "pre_scale", "pre_n", "nz_base",
        ];
        assert_eq!(names, rust);
    }
}

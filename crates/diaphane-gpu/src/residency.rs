//! Bricks within the memory budget: the plan (the core's kd split of the owned
//! box, each brick with its ghost layers), uploads slab by slab, the per-brick
//! skipping buffers, and least-recently-used eviction.  Every allocation —
//! bricks here, the frame's buffers in `frame.rs` — is counted against one
//! budget, which is never exceeded.

use std::collections::HashMap;
use std::time::Instant;

use diaphane_core::grid::kdtree::{self, Leaf};
use diaphane_core::grid::macrocell::MacrocellGrid;
use diaphane_core::grid::volume::{Brick, IndexBox};
use diaphane_core::scene::transfer::Table;

use crate::device::{Format, Gpu, GpuVoxel};
use crate::{GpuError, Result};

/// One brick of the plan: the leaf of the core's kd split (owned planes and
/// the splits above them), its stored box (ghosts included) and macrocells.
pub struct GpuBrick {
    pub leaf: Leaf,
    pub stored: IndexBox,
    pub cells: MacrocellGrid,
}

/// A brick on the device.
pub(crate) struct Resident {
    pub texture: wgpu::Texture,
    pub view: wgpu::TextureView,
    /// per macrocell: the classification's climb (composite skipping)
    pub climb: wgpu::Buffer,
    /// per macrocell: (min, max) (projections' skipping)
    pub minmax: wgpu::Buffer,
    pub bytes: u64,
    pub table_key: u64,
    pub last_used: u64,
    /// the ray caster's and the slicer's bind groups, for frame buffers of this generation
    pub bind: Option<(u64, wgpu::BindGroup)>,
    pub slice_bind: Option<(u64, wgpu::BindGroup)>,
}

/// Counters of one render (reported in the render's stats).
#[derive(Debug, Clone, Default)]
pub struct Traffic {
    pub upload_seconds: f64,
    pub uploads: u64,
    pub evictions: u64,
}

/// The bricks of a volume and which of them are on the device.
pub struct Residency {
    pub bricks: Vec<GpuBrick>,
    pub(crate) resident: HashMap<usize, Resident>,
    pub format: Format,
    budget: Option<u64>,
    pub used: u64,
    pub peak: u64,
    clock: u64,
    pub traffic: Traffic,
}

fn climb_bytes(cells: &MacrocellGrid, table: &Table) -> Vec<u8> {
    let cl = cells.classify(table);
    let mut v: Vec<u8> = cl.climb.iter().flat_map(|&t| (t as u32).to_le_bytes()).collect();
    if v.is_empty() {
        v.extend_from_slice(&[0; 4]);
    }
    v
}

impl Residency {
    /// Plan the bricks of a CPU brick: one unless the device's 3D texture limit
    /// or the budget say otherwise (a brick takes at most a third of the budget,
    /// leaving room for its cell buffers and the frame's buffers).
    pub fn plan<T: GpuVoxel>(
        gpu: &Gpu,
        cpu: &Brick<'_, T>,
        format: Format,
        budget: Option<u64>,
        (glo, ghi): (usize, usize),
    ) -> Result<Residency> {
        let max3d = gpu.summary.max_texture_3d as usize;
        let dims = cpu.grid.dims;
        let stored_bounds = cpu.stored;
        let fits = |b: &IndexBox| {
            let s = b.size();
            let inside = (0..3).all(|a| b.lo[a] >= stored_bounds.lo[a] && b.hi[a] <= stored_bounds.hi[a]);
            let bytes = (s[0] * s[1] * s[2] * format.bytes()) as u64;
            inside && s.iter().all(|&n| n <= max3d) && budget.map(|m| bytes * 3 <= m).unwrap_or(true)
        };
        // ghost planes beyond the CPU brick's stored box are not there
        let clip = |b: IndexBox| {
            let mut c = b;
            for a in 0..3 {
                c.lo[a] = c.lo[a].max(stored_bounds.lo[a]);
                c.hi[a] = c.hi[a].min(stored_bounds.hi[a]);
            }
            c
        };
        // the ghost planes around an owned box (within the domain)
        let grown = |b: &IndexBox| {
            let mut g = *b;
            for (a, &n) in dims.iter().enumerate() {
                g.lo[a] = b.lo[a].saturating_sub(glo);
                g.hi[a] = (b.hi[a] + ghi).min(n);
            }
            g
        };
        let leaves = kdtree::split_until(cpu.owned, &|b: &IndexBox| fits(&clip(grown(b))))
            .map_err(|_| GpuError::Invalid("a brick of one voxel plane does not fit the GPU limits".into()))?;
        let mut bricks = Vec::with_capacity(leaves.len());
        for leaf in leaves {
            let stored = clip(grown(&leaf.owned));
            let sub = cpu
                .data
                .sub(
                    [stored.lo[0] - cpu.stored.lo[0], stored.lo[1] - cpu.stored.lo[1], stored.lo[2] - cpu.stored.lo[2]],
                    stored.size(),
                )
                .map_err(|e| GpuError::Invalid(e.to_string()))?;
            let cells = MacrocellGrid::build(&sub);
            bricks.push(GpuBrick { leaf, stored, cells });
        }
        Ok(Residency {
            bricks,
            resident: HashMap::new(),
            format,
            budget,
            used: 0,
            peak: 0,
            clock: 0,
            traffic: Traffic::default(),
        })
    }

    /// Count `add` bytes against the budget.
    pub fn account(&mut self, add: u64) -> Result<()> {
        if let Some(b) = self.budget {
            if self.used + add > b {
                return Err(GpuError::Budget { budget: b, need: self.used + add });
            }
        }
        self.used += add;
        self.peak = self.peak.max(self.used);
        Ok(())
    }

    pub fn release(&mut self, bytes: u64) {
        self.used -= bytes;
    }

    /// Evict least recently used bricks (never `keep`) until `need` more bytes fit.
    pub fn evict_for(&mut self, gpu: &Gpu, need: u64, keep: Option<usize>) -> Result<()> {
        let Some(budget) = self.budget else { return Ok(()) };
        while self.used + need > budget {
            let victim = self
                .resident
                .iter()
                .filter(|(i, _)| Some(**i) != keep)
                .min_by_key(|(_, r)| r.last_used)
                .map(|(i, _)| *i);
            let Some(v) = victim else {
                return Err(GpuError::Budget { budget, need: self.used + need });
            };
            gpu.wait()?; // nothing in flight may still read it
            if let Some(r) = self.resident.remove(&v) {
                r.texture.destroy();
                r.climb.destroy();
                r.minmax.destroy();
                self.used -= r.bytes;
                self.traffic.evictions += 1;
            }
        }
        Ok(())
    }

    /// Make brick `i` resident (uploading it if needed) with its skipping
    /// buffers classified for `table`.
    pub fn ensure<T: GpuVoxel>(&mut self, gpu: &Gpu, cpu: &Brick<'_, T>, i: usize, table: &Table) -> Result<()> {
        self.clock += 1;
        let clock = self.clock;
        let key = table.fingerprint();
        if let Some(r) = self.resident.get_mut(&i) {
            r.last_used = clock;
            if r.table_key != key {
                gpu.queue.write_buffer(&r.climb, 0, &climb_bytes(&self.bricks[i].cells, table));
                r.table_key = key;
            }
            return Ok(());
        }
        let size = self.bricks[i].stored.size();
        let format = self.format;
        let tex_bytes = (size[0] * size[1] * size[2] * format.bytes()) as u64;
        let ncells = self.bricks[i].cells.len().max(1) as u64;
        let bytes = tex_bytes + ncells * 4 + ncells * 8;
        self.evict_for(gpu, bytes, None)?;
        self.account(bytes)?;
        let b = &self.bricks[i];
        let t0 = Instant::now();
        let texture = gpu.device.create_texture(&wgpu::TextureDescriptor {
            label: Some("brick"),
            size: wgpu::Extent3d { width: size[0] as u32, height: size[1] as u32, depth_or_array_layers: size[2] as u32 },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D3,
            format: format.wgpu(),
            usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
            view_formats: &[],
        });
        // slab by slab: never a full converted copy of the brick in memory
        let sub = cpu
            .data
            .sub([b.stored.lo[0] - cpu.stored.lo[0], b.stored.lo[1] - cpu.stored.lo[1], b.stored.lo[2] - cpu.stored.lo[2]], size)
            .map_err(|e| GpuError::Invalid(e.to_string()))?;
        let slab = ((4 << 20) / (size[0] * size[1] * format.bytes()).max(1)).clamp(1, size[2]);
        let mut buf = Vec::with_capacity(size[0] * size[1] * slab * format.bytes());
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
                        v.push(format, &mut buf);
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
                    bytes_per_row: Some((size[0] * format.bytes()) as u32),
                    rows_per_image: Some(size[1] as u32),
                },
                wgpu::Extent3d { width: size[0] as u32, height: size[1] as u32, depth_or_array_layers: (z1 - z0) as u32 },
            );
            z0 = z1;
        }
        let storage = |label: &str, size: u64| {
            gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size,
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        };
        let climb = storage("climb", ncells * 4);
        gpu.queue.write_buffer(&climb, 0, &climb_bytes(&b.cells, table));
        let minmax = storage("minmax", ncells * 8);
        let mm: Vec<u8> = b.cells.minmax.iter().flat_map(|c| [c[0].to_le_bytes(), c[1].to_le_bytes()]).flatten().collect();
        if !mm.is_empty() {
            gpu.queue.write_buffer(&minmax, 0, &mm);
        }
        gpu.wait()?;
        self.traffic.upload_seconds += t0.elapsed().as_secs_f64();
        self.traffic.uploads += 1;
        let view = texture.create_view(&wgpu::TextureViewDescriptor::default());
        self.resident.insert(i, Resident { texture, view, climb, minmax, bytes, table_key: key, last_used: clock, bind: None, slice_bind: None });
        Ok(())
    }

    pub(crate) fn get(&self, i: usize) -> &Resident {
        &self.resident[&i]
    }

    pub(crate) fn get_mut(&mut self, i: usize) -> &mut Resident {
        self.resident.get_mut(&i).expect("resident brick")
    }
}

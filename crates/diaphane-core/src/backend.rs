//! The renderer interface: what every backend (the CPU ray caster here, the
//! GPU one in `diaphane-gpu`) takes and gives.  The scene that reaches a
//! renderer is backend-neutral (DESIGN §2): camera, the baked transfer
//! function, lattice step, method, the brick (owned box, ghost layers, data)
//! and the image rectangle; nothing CPU-specific is in it.

use std::sync::atomic::{AtomicBool, AtomicUsize};

use crate::grid::bricks::{BrickedVolume, VisibleCells};
use crate::grid::macrocell::{Classification, MacrocellGrid};
use crate::image::Rect;
use crate::scene::camera::Camera;
use crate::scene::methods::Method;
use crate::scene::preint::PreTable;
use crate::scene::shading::Shading;
use crate::scene::transfer::Table;

/// Everything about a frame except the data.
#[derive(Debug, Clone)]
pub struct RenderParams {
    pub camera: Camera,
    pub width: u32,
    pub height: u32,
    /// Part of the image to render (global pixel coordinates).
    pub rect: Rect,
    /// Lattice step in units of the smallest voxel spacing.
    pub step: f64,
    pub method: Method,
    pub shading: Option<Shading>,
    /// Stop a ray once its opacity reaches this; `None` renders exactly.
    pub early_termination: Option<f32>,
    /// Closed world-space crop box `(lo, hi)`.
    pub crop: Option<([f64; 3], [f64; 3])>,
    /// World-space clip planes `(point, normal)`, at most six: a sample is kept
    /// when it lies on the non-negative side of every one (DESIGN §6).
    pub clip_planes: Vec<([f64; 3], [f64; 3])>,
    /// Task shape in pixels (width, height); `None` picks one per view: strips
    /// two pixels thick along the screen direction nearest in memory.  `[width, 1]` gives scanlines and `[1, 1]` single pixels,
    /// for measuring their cost.
    pub tile: Option<[u32; 2]>,
    /// Empty-space skipping through the macrocell grid (off only to measure it
    /// or to show that it changes nothing).
    pub skipping: bool,
    /// Shift each ray's lattice by [`crate::scene::jitter::offset`] of its
    /// pixel times the step (DESIGN §6).
    pub jitter: bool,
    /// Composite the segments between lattice samples through a pre-integrated
    /// table instead of the samples' own colour and opacity (DESIGN §6;
    /// composite only; the prepared state then carries the table).
    pub preintegrated: bool,
    /// The volume's orientation: columns are the world directions of its x, y,
    /// z index axes (orthonormal; `None` is the identity).  Rays are moved into
    /// the index frame by [`RenderParams::ray_frame`]; `crop` is given in that
    /// frame (origin + index × spacing).
    pub direction: Option<[[f64; 3]; 3]>,
}

impl RenderParams {
    pub fn new(camera: Camera, width: u32, height: u32) -> Self {
        RenderParams {
            camera,
            width,
            height,
            rect: Rect::new(0, 0, width, height),
            step: 0.5,
            method: Method::Composite,
            shading: None,
            early_termination: Some(0.99),
            crop: None,
            clip_planes: Vec::new(),
            tile: None,
            skipping: true,
            jitter: false,
            preintegrated: false,
            direction: None,
        }
    }
}

/// Cancellation and progress shared with the caller.
#[derive(Debug, Default)]
pub struct Control {
    pub cancel: AtomicBool,
    pub tiles_done: AtomicUsize,
    pub tiles_total: AtomicUsize,
}

#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RenderStats {
    /// Samples interpolated (including transparent ones, excluding skipped space).
    pub samples: u64,
    /// Rays that intersected the owned region.
    pub rays: u64,
    pub tiles: u64,
    /// Wall time of the tile loop, nanoseconds.
    pub wall_ns: u64,
    /// Execution profile, one entry per render worker.
    pub workers: Vec<WorkerProfile>,
}

/// What one render worker did during a frame (times in nanoseconds from the
/// start of the tile loop).  Between its first and last task a worker is either
/// rendering (`busy_ns`) or fetching its next task; before the first and after
/// the last it waits.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WorkerProfile {
    pub tasks: u64,
    pub busy_ns: u64,
    pub first_ns: u64,
    pub last_ns: u64,
}

/// Per-brick state that does not depend on the camera: the macrocell grid and
/// the transfer function classification it was last given.
pub struct Prepared<'a> {
    pub cells: &'a MacrocellGrid,
    pub table: &'a Table,
    /// `cells` classified against `table` (see [`MacrocellGrid::classify`]).
    pub classes: &'a Classification,
    /// A bricked float32 copy of the brick's voxels, if it has one: values are
    /// then sampled from it (the same values, fewer cache misses).
    pub bricked: Option<&'a BrickedVolume>,
    /// Which cells of `bricked` can give a value with opacity under `table`
    /// ([`VisibleCells::build`] with its opaque ranges), if built: batches
    /// of cells that cannot are rejected without loading a corner.
    pub visible: Option<&'a VisibleCells>,
    /// The pre-integrated table of `table`'s transfer function for this step
    /// (needed when `RenderParams::preintegrated`).
    pub preint: Option<&'a PreTable>,
}

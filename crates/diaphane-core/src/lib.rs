//! diaphane-core: the per-pixel and per-voxel work of diaphane.
//!
//! Everything here is plain Rust: no Python, no MPI.  The conventions are those
//! of `shared/DESIGN.md` §2 and are restated where they are implemented:
//!
//! * [`scene`]: the camera (pixel centres, ray starts and directions), the
//!   transfer function baked to a table with opacity corrected for the step,
//!   the shading coefficients, and the render-method registry;
//! * [`grid`]: zero-copy strided views over the caller's voxels, bricks with
//!   ghost layers, ownership of sample points by position, the kd split and
//!   visibility order of bricks, and the macrocell grid for empty-space skipping;
//! * [`backend`]: the renderer interface every backend implements;
//! * [`cpu`]: the CPU ray caster (lattice walk, skipping, sampling, tiles, SIMD);
//! * [`image`]: partial images, compositing operators, the projections' colour
//!   map, background, 8-bit, PNG, and sparse run-length coding;
//! * [`mesh`]: cell projection of tetrahedral meshes in visibility order.

// Tests that must also reject NaN are negated comparisons (`!(x > 0.0)`) on
// purpose; the kernels index several arrays by one axis or lane counter; and
// `is_multiple_of` is newer than the crate's minimum Rust version.
#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::needless_range_loop)]
#![allow(unknown_lints, clippy::manual_is_multiple_of)]

pub mod backend;
pub mod cpu;
pub mod error;
pub mod geom;
pub mod grid;
pub mod image;
pub mod mesh;
pub mod scene;

pub use error::{Error, Result};

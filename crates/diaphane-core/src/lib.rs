//! diaphane-core: the per-pixel and per-voxel work of diaphane.
//!
//! Everything here is plain Rust: no Python, no MPI.  The conventions are those
//! of `shared/DESIGN.md` §2 and are restated where they are implemented:
//!
//! * [`camera`]: pixel centres, ray starts and directions;
//! * [`volume`]: zero-copy strided views over the caller's voxels, bricks with
//!   ghost layers, ownership of sample points by position;
//! * [`transfer`]: piecewise-linear transfer functions baked to a table with
//!   opacity corrected for the step;
//! * [`macrocell`]: the min/max grid used for empty-space skipping;
//! * [`raycast`]: the lattice walk and the render-method registry;
//! * [`image`]: partial images, compositing operators, background, 8-bit and PNG;
//! * [`mesh`]: cell projection of tetrahedral meshes in visibility order.

pub mod camera;
pub mod error;
pub mod geom;
pub mod image;
pub mod macrocell;
pub mod mesh;
pub mod raycast;
pub mod sparse;
pub mod transfer;
pub mod volume;

pub use error::{Error, Result};

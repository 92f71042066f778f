//! The voxel grid and its parts: zero-copy strided views of the caller's
//! voxels, bricks with ghost layers, ownership of sample points by position,
//! the kd split of a box into bricks and their visibility order, and the
//! macrocell min/max grid used for empty-space skipping.

pub mod bricks;
pub mod cost;
pub mod kdtree;
pub mod macrocell;
pub mod volume;

//! What a frame is made of, independent of any backend: the camera (pixel
//! centres, ray starts and directions), the transfer function baked to a
//! table, the shading coefficients, and the render-method registry.

pub mod camera;
pub mod jitter;
pub mod methods;
pub mod orientation;
pub mod preint;
pub mod shading;
pub mod transfer;

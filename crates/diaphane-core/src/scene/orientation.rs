//! Oriented volumes (DESIGN §6): rays are carried into the volume's index frame.
//!
//! A volume may carry `direction`, an orthonormal 3×3 matrix D (a rotation or
//! a reflection) whose columns are the world directions of its x, y, z index
//! axes: world = origin + D · (i·sx, j·sy, k·sz).  Everything inside a
//! renderer (lattice, ownership, bricks, ghosts, macrocells, kd-tree) stays in
//! the *index frame*, where voxel (i, j, k) sits at origin + (i·sx, j·sy, k·sz)
//! as for an unrotated volume; only the ray frame moves: a world point w maps
//! to origin + Dᵀ (w − origin) and a world vector v to Dᵀ v.
//!
//! The frame's `right` and `up` are mapped as they are, never recomputed by a
//! cross product: under a reflection Dᵀr ≠ Dᵀf × Dᵀu, and the mapped vectors are
//! the ones that put every pixel on the same world ray as before.

use crate::backend::RenderParams;
use crate::error::{invalid, Result};
use crate::geom::Vec3;
use crate::scene::camera::{Camera, RayFrame};

/// How far from orthonormal a direction matrix may be (|DᵀD − I|, per entry).
pub const ORTHONORMAL_TOLERANCE: f64 = 1e-6;

/// Check that `d` (rows of a 3×3 matrix) is finite and orthonormal.
pub fn validate_direction(d: &[[f64; 3]; 3]) -> Result<()> {
    if d.iter().flatten().any(|v| !v.is_finite()) {
        return invalid(format!("volume direction must be finite, got {d:?}"));
    }
    for a in 0..3 {
        for b in 0..3 {
            let dot: f64 = (0..3).map(|r| d[r][a] * d[r][b]).sum();
            let want = if a == b { 1.0 } else { 0.0 };
            if (dot - want).abs() > ORTHONORMAL_TOLERANCE {
                return invalid(format!(
                    "volume direction must be orthonormal (a rotation or reflection; shear is refused), got {d:?}"
                ));
            }
        }
    }
    Ok(())
}

/// Dᵀ v: a world vector in the index frame.
#[inline]
fn to_index(d: &[[f64; 3]; 3], v: Vec3) -> Vec3 {
    let c = |a: usize| d[0][a] * v.x + d[1][a] * v.y + d[2][a] * v.z;
    Vec3::new(c(0), c(1), c(2))
}

/// The ray frame in the index frame of a volume whose voxel (0, 0, 0) is at
/// `origin` and whose index axes point along the columns of `d`.
pub fn index_frame(frame: &RayFrame, d: &[[f64; 3]; 3], origin: [f64; 3]) -> RayFrame {
    let o = Vec3::from_array(origin);
    RayFrame {
        eye: o + to_index(d, frame.eye - o),
        forward: to_index(d, frame.forward),
        right: to_index(d, frame.right),
        up: to_index(d, frame.up),
        ..*frame
    }
}

impl RenderParams {
    /// The frame that shoots this frame's rays in the index frame of a volume
    /// with voxel (0, 0, 0) at `origin` (the whole domain's origin, the same for
    /// every brick): every backend takes its rays from here.
    pub fn ray_frame(&self, origin: [f64; 3]) -> Result<RayFrame> {
        let frame = self.camera.frame(self.width, self.height)?;
        match &self.direction {
            None => Ok(frame),
            Some(d) => {
                validate_direction(d)?;
                Ok(index_frame(&frame, d, origin))
            }
        }
    }

    /// The camera moved into the index frame (its eye and view direction; for
    /// the visibility order of bricks, which is decided in index space).
    pub fn index_camera(&self, origin: [f64; 3]) -> Camera {
        match &self.direction {
            None => self.camera,
            Some(d) => {
                let o = Vec3::from_array(origin);
                let position = o + to_index(d, self.camera.position - o);
                Camera {
                    position,
                    focal_point: o + to_index(d, self.camera.focal_point - o),
                    view_up: to_index(d, self.camera.view_up),
                    projection: self.camera.projection,
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::camera::Projection;

    fn cam() -> Camera {
        Camera {
            position: Vec3::new(3.0, -40.0, 12.0),
            focal_point: Vec3::new(5.0, 4.0, 2.0),
            view_up: Vec3::new(0.0, 0.0, 1.0),
            projection: Projection::Perspective { fov_deg: 35.0 },
        }
    }

    /// Maps an index-frame point back to the world.
    fn to_world(d: &[[f64; 3]; 3], o: Vec3, p: Vec3) -> Vec3 {
        let q = p - o;
        o + Vec3::new(
            d[0][0] * q.x + d[0][1] * q.y + d[0][2] * q.z,
            d[1][0] * q.x + d[1][1] * q.y + d[1][2] * q.z,
            d[2][0] * q.x + d[2][1] * q.y + d[2][2] * q.z,
        )
    }

    #[test]
    fn every_pixel_keeps_its_world_ray_under_rotations_and_reflections() {
        let (s, c) = (0.5f64, 0.75f64.sqrt());
        let rotation = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
        let flip_x = [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let permute = [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]];
        let origin = [1.0, 2.0, -3.0];
        for d in [rotation, flip_x, permute] {
            validate_direction(&d).unwrap();
            for proj in [Projection::Perspective { fov_deg: 35.0 }, Projection::Orthographic { view_height: 9.0 }] {
                let mut p = RenderParams::new(Camera { projection: proj, ..cam() }, 31, 17);
                let world = p.ray_frame(origin).unwrap();
                p.direction = Some(d);
                let index = p.ray_frame(origin).unwrap();
                for (px, py) in [(0, 0), (30, 16), (12, 5)] {
                    let (s0, d0) = world.ray(px, py);
                    let (s1, d1) = index.ray(px, py);
                    let o = Vec3::from_array(origin);
                    let (a, b) = (to_world(&d, o, s1), to_world(&d, o, s1 + d1));
                    assert!((a - s0).norm() < 1e-9, "start {a:?} != {s0:?}");
                    assert!(((b - a) - d0).norm() < 1e-9, "direction {:?} != {d0:?}", b - a);
                    // and projecting the mapped point gives the same pixel back
                    let (x, y) = index.project(s1 + d1 * 7.0).unwrap();
                    assert!((x - px as f64 - 0.5).abs() < 1e-7 && (y - py as f64 - 0.5).abs() < 1e-7);
                }
            }
        }
    }

    #[test]
    fn shear_and_scaling_are_refused() {
        let shear = [[1.0, 0.2, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let scaled = [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        for d in [shear, scaled] {
            let err = validate_direction(&d).unwrap_err().to_string();
            assert!(err.contains("orthonormal"), "{err}");
        }
    }
}

//! Cameras and the rays they shoot.
//!
//! Right-handed world.  The view direction is `focal_point - position`; the
//! image's right vector is `dir × view_up` and its up vector `right × dir`, so a
//! `view_up` that is not perpendicular to the view is orthogonalised, as in VTK.
//! Image row 0 is the top row and the ray of pixel `(px, py)` passes through the
//! pixel centre `(px + 0.5, py + 0.5)`.  Perspective rays start at the eye and
//! have unit direction; orthographic rays start on the plane through `position`
//! perpendicular to the view direction.

use crate::error::{invalid, Result};
use crate::geom::Vec3;

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Projection {
    /// Vertical field of view in degrees, in (0, 180).
    Perspective { fov_deg: f64 },
    /// Full height of the view in world units (VTK's parallel scale is half of it).
    Orthographic { view_height: f64 },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub position: Vec3,
    pub focal_point: Vec3,
    pub view_up: Vec3,
    pub projection: Projection,
}

/// Everything needed to generate the ray of any pixel of one image size.
#[derive(Debug, Clone, Copy)]
pub struct RayFrame {
    pub eye: Vec3,
    pub forward: Vec3,
    pub right: Vec3,
    pub up: Vec3,
    /// Half extents of the image plane: tangents (perspective) or world units (orthographic).
    pub half_w: f64,
    pub half_h: f64,
    pub width: u32,
    pub height: u32,
    pub orthographic: bool,
}

impl Camera {
    pub fn validate(&self) -> Result<()> {
        for (name, v) in [
            ("position", self.position),
            ("focal_point", self.focal_point),
            ("view_up", self.view_up),
        ] {
            if !v.is_finite() {
                return invalid(format!("camera {name} must be finite, got {:?}", v.to_array()));
            }
        }
        let dir = self.focal_point - self.position;
        if dir.norm() == 0.0 {
            return invalid("camera position and focal_point coincide");
        }
        let up_n = self.view_up.norm();
        if up_n == 0.0 {
            return invalid("camera view_up is the zero vector");
        }
        let sin = dir.normalized().cross(self.view_up * (1.0 / up_n)).norm();
        if sin < 1e-9 {
            return invalid("camera view_up is parallel to the view direction");
        }
        match self.projection {
            Projection::Perspective { fov_deg } => {
                if !(fov_deg > 0.0 && fov_deg < 180.0) {
                    return invalid(format!(
                        "camera fov must be in (0, 180) degrees, got {fov_deg}"
                    ));
                }
            }
            Projection::Orthographic { view_height } => {
                if !(view_height > 0.0 && view_height.is_finite()) {
                    return invalid(format!(
                        "camera view_height must be positive, got {view_height}"
                    ));
                }
            }
        }
        Ok(())
    }

    pub fn frame(&self, width: u32, height: u32) -> Result<RayFrame> {
        self.validate()?;
        if width == 0 || height == 0 {
            return invalid(format!("image size must be positive, got {width}x{height}"));
        }
        let forward = (self.focal_point - self.position).normalized();
        let right = forward.cross(self.view_up).normalized();
        let up = right.cross(forward);
        let aspect = width as f64 / height as f64;
        let (half_h, orthographic) = match self.projection {
            Projection::Perspective { fov_deg } => ((fov_deg.to_radians() * 0.5).tan(), false),
            Projection::Orthographic { view_height } => (0.5 * view_height, true),
        };
        Ok(RayFrame {
            eye: self.position,
            forward,
            right,
            up,
            half_w: half_h * aspect,
            half_h,
            width,
            height,
            orthographic,
        })
    }
}

impl RayFrame {
    /// Start and unit direction of the ray through the centre of pixel `(px, py)`.
    #[inline]
    pub fn ray(&self, px: u32, py: u32) -> (Vec3, Vec3) {
        // divisions, not reciprocal multiplies: pixel centres that should fall
        // on voxel planes do so exactly this way (tests/test_oracles.py)
        let sx = ((px as f64 + 0.5) / self.width as f64) * 2.0 - 1.0;
        let sy = 1.0 - ((py as f64 + 0.5) / self.height as f64) * 2.0;
        let offset = self.right * (sx * self.half_w) + self.up * (sy * self.half_h);
        if self.orthographic {
            (self.eye + offset, self.forward)
        } else {
            (self.eye, (self.forward + offset).normalized())
        }
    }

    /// Continuous image coordinates of a world point (pixel `px` covers `[px, px+1)`),
    /// or `None` when the point is not strictly in front of the eye (perspective).
    pub fn project(&self, p: Vec3) -> Option<(f64, f64)> {
        let v = p - self.eye;
        let depth = v.dot(self.forward);
        let (sx, sy) = if self.orthographic {
            (v.dot(self.right) / self.half_w, v.dot(self.up) / self.half_h)
        } else {
            if depth <= 1e-12 * v.norm().max(1e-300) {
                return None;
            }
            (v.dot(self.right) / (depth * self.half_w), v.dot(self.up) / (depth * self.half_h))
        };
        Some((
            (sx + 1.0) * 0.5 * self.width as f64,
            (1.0 - sy) * 0.5 * self.height as f64,
        ))
    }

    /// Depth of a point along the view direction, measured from the eye (or the
    /// orthographic start plane).
    pub fn depth(&self, p: Vec3) -> f64 {
        (p - self.eye).dot(self.forward)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam(proj: Projection) -> Camera {
        Camera {
            position: Vec3::new(0.0, -5.0, 0.0),
            focal_point: Vec3::new(0.0, 0.0, 0.0),
            view_up: Vec3::new(0.0, 0.0, 1.0),
            projection: proj,
        }
    }

    #[test]
    fn centre_ray_is_the_view_direction() {
        let f = cam(Projection::Perspective { fov_deg: 30.0 }).frame(2, 2).unwrap();
        let (s, d) = f.ray(0, 0);
        assert_eq!(s, Vec3::new(0.0, -5.0, 0.0));
        // pixel (0,0) is top-left: ray goes left (-x) and up (+z)
        assert!(d.x < 0.0 && d.z > 0.0 && d.y > 0.0);
        assert!((d.norm() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn projection_inverts_rays() {
        for proj in [
            Projection::Perspective { fov_deg: 40.0 },
            Projection::Orthographic { view_height: 3.0 },
        ] {
            let f = cam(proj).frame(64, 48).unwrap();
            let (s, d) = f.ray(10, 7);
            let (x, y) = f.project(s + d * 3.0).unwrap();
            assert!((x - 10.5).abs() < 1e-9 && (y - 7.5).abs() < 1e-9, "{x} {y}");
        }
    }

    #[test]
    fn bad_cameras_are_refused() {
        let mut c = cam(Projection::Perspective { fov_deg: 180.0 });
        assert!(c.validate().is_err());
        c.projection = Projection::Perspective { fov_deg: 30.0 };
        c.view_up = Vec3::new(0.0, 1.0, 0.0);
        assert!(c.validate().is_err());
        c.view_up = Vec3::new(0.0, 0.0, 1.0);
        c.focal_point = c.position;
        assert!(c.validate().is_err());
    }
}

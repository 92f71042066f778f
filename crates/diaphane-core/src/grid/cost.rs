//! What a brick will cost to render, predicted before it is rendered: per
//! macrocell, zero where the method skips the cell (transparent under the
//! transfer function, or no finite voxel), else the pixels its box covers on
//! screen.  A ray caster samples a cell about once per covering pixel per step
//! through it, so this is proportional to the samples it will interpolate
//! (without early termination).  The sort-last balancer moves its split planes
//! with it before a first frame, or a frame after a transfer-function change,
//! has been measured.

use crate::geom::Vec3;
use crate::grid::macrocell::{Classification, MacrocellGrid};
use crate::grid::volume::Grid;
use crate::scene::camera::RayFrame;

/// Predicted cost of every base macrocell (x fastest) of a brick whose stored
/// box starts at `stored_lo` and has `shape` voxels.  `opacity` says whether
/// the method skips transparent cells (composite) or only empty ones.
pub fn projected_cost(
    cells: &MacrocellGrid,
    classes: &Classification,
    grid: &Grid,
    stored_lo: [usize; 3],
    shape: [usize; 3],
    frame: &RayFrame,
    opacity: bool,
) -> Vec<f32> {
    let c = 1usize << cells.shift;
    let (w, h) = (frame.width as f64, frame.height as f64);
    let d = cells.dims;
    let mut out = vec![0.0f32; cells.len()];
    for mz in 0..d[2] {
        for my in 0..d[1] {
            for mx in 0..d[0] {
                let i = mx + d[0] * (my + d[1] * mz);
                let [lo, hi] = cells.minmax[i];
                let skipped = if opacity { classes.transparent[i] != 0 } else { lo > hi };
                if skipped {
                    continue;
                }
                let m = [mx, my, mz];
                let corner = |n: usize| {
                    let p = [0, 1, 2].map(|a| {
                        let plane = if n >> a & 1 == 0 { m[a] * c } else { ((m[a] + 1) * c).min(shape[a] - 1) };
                        grid.origin[a] + (stored_lo[a] + plane) as f64 * grid.spacing[a]
                    });
                    Vec3::new(p[0], p[1], p[2])
                };
                out[i] = covered_pixels(frame, corner, w, h) as f32;
            }
        }
    }
    out
}

/// Pixels of the image covered by the bounding rectangle of a box's projected
/// corners; a box that reaches behind the eye counts as the whole image (when a
/// part of it is in front) or nothing (when it is all behind).
fn covered_pixels(frame: &RayFrame, corner: impl Fn(usize) -> Vec3, w: f64, h: f64) -> f64 {
    let (mut x0, mut y0, mut x1, mut y1) = (f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
    let (mut behind, mut front) = (false, false);
    for n in 0..8 {
        let p = corner(n);
        match frame.project(p) {
            Some((x, y)) => {
                front = true;
                (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
            }
            None => behind = true,
        }
    }
    if behind {
        return if front { w * h } else { 0.0 };
    }
    let (cx0, cx1) = (x0.clamp(0.0, w), x1.clamp(0.0, w));
    let (cy0, cy1) = (y0.clamp(0.0, h), y1.clamp(0.0, h));
    (cx1 - cx0).max(0.0) * (cy1 - cy0).max(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::volume::StridedView;
    use crate::scene::camera::{Camera, Projection};
    use crate::scene::transfer::TransferFunction;

    #[test]
    fn cells_off_screen_or_transparent_cost_nothing() {
        let n = 32;
        let data: Vec<f32> = (0..n * n * n).map(|i| if i % n < n / 2 { 0.0 } else { 1.0 }).collect();
        let view = StridedView::from_slice(&data, [n, n, n]).unwrap();
        let cells = MacrocellGrid::build(&view);
        let tf = TransferFunction { colors: vec![(0.0, [1.0; 3]), (1.0, [1.0; 3])], opacities: vec![(0.0, 0.0), (0.9, 0.0), (1.0, 0.5)], domain: (0.0, 1.0) };
        let table = tf.bake(1024, 1.0).unwrap();
        let classes = cells.classify(&table);
        let grid = Grid { dims: [n, n, n], spacing: [1.0; 3], origin: [0.0; 3] };
        let cam = |eye: [f64; 3]| Camera {
            position: Vec3::new(eye[0], eye[1], eye[2]),
            focal_point: Vec3::new(16.0, 16.0, 16.0),
            view_up: Vec3::new(0.0, 0.0, 1.0),
            projection: Projection::Perspective { fov_deg: 30.0 },
        };
        let frame = cam([16.0, -80.0, 16.0]).frame(64, 64).unwrap();
        let cost = projected_cost(&cells, &classes, &grid, [0; 3], [n; 3], &frame, true);
        let d = cells.dims;
        for mz in 0..d[2] {
            for my in 0..d[1] {
                for mx in 0..d[0] {
                    let v = cost[mx + d[0] * (my + d[1] * mz)];
                    // x < 16 holds zeros: transparent (a cell reaching plane 16 is not); the rest is seen
                    assert_eq!(v > 0.0, (mx + 1) * (1 << cells.shift) >= n / 2, "{mx} {my} {mz}");
                }
            }
        }
        let unshaded = projected_cost(&cells, &classes, &grid, [0; 3], [n; 3], &frame, false);
        assert!(unshaded.iter().all(|&v| v > 0.0), "without opacity every finite cell is sampled");
        // looking away from the volume: nothing is on screen
        let away = Camera { focal_point: Vec3::new(16.0, -200.0, 16.0), ..cam([16.0, -80.0, 16.0]) };
        let cost = projected_cost(&cells, &classes, &grid, [0; 3], [n; 3], &away.frame(64, 64).unwrap(), true);
        assert!(cost.iter().all(|&v| v == 0.0));
    }
}

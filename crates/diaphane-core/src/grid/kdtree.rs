//! Splitting a box of voxel planes into bricks, and the visibility order of
//! the bricks for a camera.
//!
//! A split at plane `s` along an axis gives the low child the planes `[lo, s)`
//! and the high child `[s, hi)`; ownership by position (DESIGN §2) then gives
//! every sample to exactly one brick.  At every split the child on the eye's
//! side of the plane is in front (orthographic: the side the view direction
//! enters first); this holds with the eye anywhere, inside the volume
//! included, because a ray crosses each split plane at most once.  Ranks split
//! the whole grid the same way in Python (`diaphane.decompose.kdtree`); a
//! backend that must cut its own brick further (the GPU, within its texture
//! limit and memory budget) uses [`split_until`].

use crate::error::{invalid, Result};
use crate::grid::volume::{Grid, IndexBox};
use crate::scene::camera::{Camera, Projection};

/// One split on the way from the root to a leaf: axis, plane, and whether the
/// leaf lies on the low side.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Split {
    pub axis: usize,
    pub plane: usize,
    pub low: bool,
}

/// A leaf of a kd split: the planes it owns and the splits above it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Leaf {
    pub owned: IndexBox,
    pub path: Vec<Split>,
}

/// Halve `owned` along its longest axis (in planes) until every part `fits`;
/// leaves come low child first.  A part of one plane that still does not fit
/// is an error.
pub fn split_until(owned: IndexBox, fits: &dyn Fn(&IndexBox) -> bool) -> Result<Vec<Leaf>> {
    let mut out = Vec::new();
    split_into(owned, fits, Vec::new(), &mut out)?;
    Ok(out)
}

fn split_into(owned: IndexBox, fits: &dyn Fn(&IndexBox) -> bool, path: Vec<Split>, out: &mut Vec<Leaf>) -> Result<()> {
    if fits(&owned) {
        out.push(Leaf { owned, path });
        return Ok(());
    }
    let s = owned.size();
    let axis = (0..3).max_by_key(|&a| s[a]).unwrap_or(0);
    if s[axis] < 2 {
        return invalid("a brick of one voxel plane does not fit".to_string());
    }
    let plane = owned.lo[axis] + s[axis] / 2;
    let (mut lo, mut hi) = (owned, owned);
    lo.hi[axis] = plane;
    hi.lo[axis] = plane;
    for (child, low) in [(lo, true), (hi, false)] {
        let mut p = path.clone();
        p.push(Split { axis, plane, low });
        split_into(child, fits, p, out)?;
    }
    Ok(())
}

/// Indices of `leaves` front to back for `camera` (world planes from `grid`).
pub fn visibility_order(leaves: &[Leaf], camera: &Camera, grid: &Grid) -> Vec<usize> {
    let forward = (camera.focal_point - camera.position).normalized();
    let ortho = matches!(camera.projection, Projection::Orthographic { .. });
    let mut idx: Vec<usize> = (0..leaves.len()).collect();
    // at the first split where two leaves part, the one on the eye's side goes first
    idx.sort_by(|&a, &b| {
        for (x, y) in leaves[a].path.iter().zip(leaves[b].path.iter()) {
            if x.low != y.low {
                let low_first =
                    if ortho { forward.get(x.axis) >= 0.0 } else { camera.position.get(x.axis) < grid.plane(x.axis, x.plane) };
                return if x.low == low_first { std::cmp::Ordering::Less } else { std::cmp::Ordering::Greater };
            }
        }
        std::cmp::Ordering::Equal
    });
    idx
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::Vec3;

    #[test]
    fn leaves_partition_the_box_and_order_follows_the_eye() {
        let root = IndexBox::new([0, 0, 0], [40, 20, 10]);
        let leaves = split_until(root, &|b| b.size().iter().product::<usize>() <= 1000).unwrap();
        let total: usize = leaves.iter().map(|l| l.owned.size().iter().product::<usize>()).sum();
        assert_eq!(total, 8000);
        assert!(leaves.iter().all(|l| root.contains(&l.owned)));
        let grid = Grid { dims: [40, 20, 10], spacing: [1.0; 3], origin: [0.0; 3] };
        for (eye, first_low) in [(-50.0, true), (90.0, false)] {
            let cam = Camera {
                position: Vec3::new(eye, 10.0, 5.0),
                focal_point: Vec3::new(20.0, 10.0, 5.0),
                view_up: Vec3::new(0.0, 0.0, 1.0),
                projection: Projection::Perspective { fov_deg: 30.0 },
            };
            let order = visibility_order(&leaves, &cam, &grid);
            let first = &leaves[order[0]].owned;
            assert_eq!(first.lo[0] == 0, first_low, "the brick nearest the eye comes first");
        }
        assert!(split_until(IndexBox::new([0, 0, 0], [1, 1, 1]), &|_| false).is_err());
    }
}

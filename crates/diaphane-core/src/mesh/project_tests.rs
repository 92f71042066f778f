//! Tests of the cell and face rasterisers.

use super::*;
use crate::scene::camera::{Camera, Projection};
use crate::geom::Vec3;
use crate::mesh::tetra::{tests::cube_mesh, Values};

fn single() -> TetMesh {
    TetMesh::new(
        vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        vec![[0, 1, 2, 3]],
        Values::Point(vec![0.0, 1.0, 2.0, 3.0]),
    )
    .unwrap()
}

fn camera(pos: [f64; 3], at: [f64; 3], proj: Projection) -> Camera {
    Camera { position: Vec3::from_array(pos), focal_point: Vec3::from_array(at), view_up: Vec3::new(0.0, 0.0, 1.0), projection: proj }
}

#[test]
fn a_ray_through_a_tetrahedron_enters_before_it_leaves() {
    let m = single();
    for proj in [Projection::Perspective { fov_deg: 40.0 }, Projection::Orthographic { view_height: 2.0 }] {
        let cam = camera([0.2, -4.0, 0.25], [0.2, 0.0, 0.25], proj);
        let frame = cam.frame(33, 33).unwrap();
        let view = View::new(&m, &frame, Rect::new(0, 0, 33, 33));
        let cell = CellRaster::new(&view, &m, 0);
        let mut hits = 0;
        cell.raster(&view, |i, s| {
            hits += 1;
            assert!(s.t0 > 0.0 && s.t1 >= s.t0, "{i}: {s:?}");
            // the value is x + 2y + 3z: check it at both ends
            let (px, py) = (i % 33, i / 33);
            let (o, d) = frame.ray(px as u32, py as u32);
            for (t, v) in [(s.t0, s.v0), (s.t1, s.v1)] {
                let dist = if frame.orthographic { t } else { t / d.dot(frame.forward) };
                let p = o + d * dist;
                let want = p.x + 2.0 * p.y + 3.0 * p.z;
                assert!((v - want).abs() < 1e-9, "{v} vs {want} at {p:?}");
            }
        });
        assert!(hits > 20, "{hits}");
    }
}

#[test]
fn cells_of_a_cube_tile_every_ray_exactly() {
    // a view straight along an axis with pixel centres on the cell faces:
    // every ray's segments must add up to the cube's depth, with no
    // overlap (the symbolic perturbation decides ties)
    let m = cube_mesh(4, |p| p[2] as f32);
    for proj in [Projection::Orthographic { view_height: 1.0 }, Projection::Perspective { fov_deg: 20.0 }] {
        let cam = camera([0.5, -3.0, 0.5], [0.5, 0.0, 0.5], proj);
        let (w, h) = (16, 16);
        let frame = cam.frame(w, h).unwrap();
        let view = View::new(&m, &frame, Rect::new(0, 0, w, h));
        let mut spans: Vec<Vec<(f64, f64)>> = vec![Vec::new(); (w * h) as usize];
        for t in 0..m.len() {
            let cell = CellRaster::new(&view, &m, t);
            cell.raster(&view, |i, s| spans[i].push((s.t0, s.t1)));
        }
        for (i, s) in spans.iter_mut().enumerate() {
            s.retain(|a| a.1 - a.0 > 1e-12);
            s.sort_by(|a, b| a.0.total_cmp(&b.0));
            if s.is_empty() {
                continue;
            }
            // neighbours share the crossing exactly; a cell the ray only
            // touches (along an edge) has zero length up to rounding
            for w2 in s.windows(2) {
                assert!((w2[0].1 - w2[1].0).abs() <= 1e-14 * w2[0].1.abs(), "pixel {i}: gap or overlap in {s:?}");
            }
        }
        let covered = spans.iter().filter(|s| !s.is_empty()).count();
        if matches!(proj, Projection::Orthographic { .. }) {
            assert_eq!(covered, (w * h) as usize);
            for s in &spans {
                assert!((s[s.len() - 1].1 - s[0].0 - 1.0).abs() < 1e-12);
            }
        } else {
            assert!(covered > 0);
        }
    }
}

#[test]
fn the_cell_holding_the_eye_starts_at_the_eye() {
    let m = single();
    let cam = camera([0.1, 0.1, 0.1], [1.0, 1.0, 0.3], Projection::Perspective { fov_deg: 60.0 });
    let frame = cam.frame(9, 9).unwrap();
    let view = View::new(&m, &frame, Rect::new(0, 0, 9, 9));
    let cell = CellRaster::new(&view, &m, 0);
    let mut n = 0;
    cell.raster(&view, |_, s| {
        n += 1;
        assert_eq!(s.t0, 0.0);
        assert!((s.v0 - 0.6).abs() < 1e-9, "{s:?}"); // x + 2y + 3z at the eye
    });
    assert_eq!(n, 81);
}

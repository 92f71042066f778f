//! Frame-level tests: threads, rectangles and cycles change no bit.

use super::tetra::tests::cube_mesh;
use super::*;
use crate::scene::camera::Projection;
use crate::geom::Vec3;

fn tf() -> TransferFunction {
    TransferFunction {
        colors: vec![(0.0, [0.1, 0.2, 0.9]), (0.5, [0.9, 0.9, 0.2]), (1.0, [0.9, 0.1, 0.1])],
        opacities: vec![(0.0, 0.05), (0.6, 0.6), (1.0, 0.2)],
        domain: (0.0, 1.0),
    }
}

fn params(method: Method, proj: Projection, pos: [f64; 3]) -> MeshParams {
    MeshParams {
        camera: Camera {
            position: Vec3::from_array(pos),
            focal_point: Vec3::new(0.5, 0.5, 0.5),
            view_up: Vec3::new(0.0, 0.0, 1.0),
            projection: proj,
        },
        width: 40,
        height: 30,
        rect: Rect::new(0, 0, 40, 30),
        method,
        unit_distance: 0.2,
        early_termination: None,
        clip_planes: Vec::new(),
    }
}

fn render_with(mesh: &TetMesh, p: &MeshParams, threads: usize) -> (PartialImage, MeshStats) {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    pool.install(|| render(mesh, &tf(), p, &Control::default())).unwrap()
}

#[test]
fn threads_and_rectangles_change_no_bit() {
    let mesh = cube_mesh(5, |p| (p[0] * 0.6 + p[1] * 0.3 + p[2] * p[2] * 0.4) as f32);
    for method in [Method::Composite, Method::Maximum, Method::Average] {
        for (proj, pos) in [
            (Projection::Perspective { fov_deg: 40.0 }, [2.3, -1.9, 1.7]),
            (Projection::Orthographic { view_height: 1.9 }, [0.5, -4.0, 0.5]),
            (Projection::Perspective { fov_deg: 70.0 }, [0.45, 0.4, 0.55]),
        ] {
            let p = params(method, proj, pos);
            let (one, s1) = render_with(&mesh, &p, 1);
            let (two, _) = render_with(&mesh, &p, 3);
            assert_eq!(one.data, two.data, "{method:?} {proj:?}");
            assert!(one.bbox.is_some() && s1.segments > 0);
            for (y0, y1) in [(0, 7), (7, 19), (19, 30)] {
                let mut q = p.clone();
                q.rect = Rect::new(0, y0, 40, y1);
                let (strip, _) = render_with(&mesh, &q, 2);
                let w = 40usize;
                match (&strip.data, &one.data) {
                    (PartialData::Color(s), PartialData::Color(f)) => {
                        assert_eq!(s[..], f[y0 as usize * w * 4..y1 as usize * w * 4], "{method:?} {proj:?} strip {y0}")
                    }
                    (PartialData::Scalar { value: s, count: c }, PartialData::Scalar { value: f, count: fc }) => {
                        assert_eq!(s[..], f[y0 as usize * w..y1 as usize * w]);
                        assert_eq!(c[..], fc[y0 as usize * w..y1 as usize * w]);
                    }
                    _ => unreachable!(),
                }
            }
        }
    }
}

#[test]
fn a_hole_orders_across_the_gap() {
    let full = cube_mesh(4, |p| p[0] as f32);
    // drop a slab of cells in the middle: rays cross a gap
    let tets: Vec<[u32; 4]> = full
        .tets
        .iter()
        .copied()
        .filter(|t| {
            let c: f64 = t.iter().map(|&v| full.points[v as usize][1]).sum::<f64>() / 4.0;
            !(0.45..0.55).contains(&c) && !(0.25..0.5).contains(&c)
        })
        .collect();
    let mesh = TetMesh::new(full.points.clone(), tets, full.values.clone()).unwrap();
    assert!(!mesh.convex);
    let p = params(Method::Composite, Projection::Perspective { fov_deg: 40.0 }, [0.6, -2.5, 0.7]);
    let (one, st) = render_with(&mesh, &p, 1);
    let (two, _) = render_with(&mesh, &p, 2);
    assert_eq!(one.data, two.data);
    assert!(st.gap_edges > 0, "{st:?}");
}

#[test]
fn early_termination_skips_hidden_cells_and_changes_no_live_pixel() {
    // dense enough that most rays turn opaque within a few cells
    let mesh = cube_mesh(8, |p| (p[0] * 0.5 + p[1] * 0.3 + p[2] * 0.2) as f32);
    let mut p = params(Method::Composite, Projection::Perspective { fov_deg: 40.0 }, [2.3, -1.9, 1.7]);
    p.unit_distance = 0.01;
    let (full, _) = render_with(&mesh, &p, 1);
    p.early_termination = Some(0.9);
    let (one, st) = render_with(&mesh, &p, 1);
    let (three, st3) = render_with(&mesh, &p, 3);
    assert_eq!(one.data, three.data);
    assert!(st.hidden > st.kept / 10 && st3.hidden > 0, "{} of {} cells hidden", st.hidden, st.kept);
    let (PartialData::Color(e), PartialData::Color(f)) = (&one.data, &full.data) else { unreachable!() };
    let mut stopped = 0;
    for (pe, pf) in e.chunks(4).zip(f.chunks(4)) {
        if pe[3] < 0.9 {
            // never reached the threshold: every segment was taken
            assert_eq!(pe, pf);
        } else {
            stopped += 1;
            assert!(pe[3] <= pf[3] + 1e-6, "{pe:?} {pf:?}");
        }
    }
    assert!(stopped > 100, "{stopped}");
    // strips skip by their own tiles
    for (y0, y1) in [(0, 11), (11, 30)] {
        let mut q = p.clone();
        q.rect = Rect::new(0, y0, 40, y1);
        let (strip, _) = render_with(&mesh, &q, 2);
        let (PartialData::Color(s), PartialData::Color(e)) = (&strip.data, &one.data) else { unreachable!() };
        assert_eq!(s[..], e[y0 as usize * 160..y1 as usize * 160]);
    }
}

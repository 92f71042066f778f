//! Render the benchmark scene (Marschner–Lobb, narrow opacity bands, perspective
//! 30°, 7 units away, 30° elevation) and print time and samples; used with
//! `valgrind --tool=callgrind` to count instructions per sample.
//!
//! cargo run --release --example render_ml -p diaphane-core -- [n] [size] [threads] [reps]

use std::time::Instant;

use diaphane_core::scene::camera::{Camera, Projection};
use diaphane_core::geom::Vec3;
use diaphane_core::grid::macrocell::MacrocellGrid;
use diaphane_core::cpu::{render, Control, Prepared, RenderParams};
use diaphane_core::scene::transfer::TransferFunction;
use diaphane_core::grid::volume::{Brick, StridedView};

fn main() {
    let args: Vec<usize> = std::env::args().skip(1).map(|a| a.parse().expect("numbers")).collect();
    let n = *args.first().unwrap_or(&256);
    let size = *args.get(1).unwrap_or(&512) as u32;
    let threads = *args.get(2).unwrap_or(&1);
    let reps = *args.get(3).unwrap_or(&1);
    let mut data = vec![0f32; n * n * n];
    let c = |i: usize| -1.0 + 2.0 * i as f64 / (n - 1) as f64;
    for k in 0..n {
        for j in 0..n {
            for i in 0..n {
                let (x, y, z) = (c(i), c(j), c(k));
                let r = (x * x + y * y).sqrt();
                let rho_r = (2.0 * std::f64::consts::PI * 6.0 * (std::f64::consts::PI * r / 2.0).cos()).cos();
                data[(k * n + j) * n + i] =
                    ((1.0 - (std::f64::consts::PI * z / 2.0).sin() + 0.25 * (1.0 + rho_r)) / 2.5) as f32;
            }
        }
    }
    let s = 2.0 / (n - 1) as f64;
    let view = StridedView::from_slice(&data, [n, n, n]).unwrap();
    let brick = Brick::whole(view, [s; 3], [-1.0; 3]).unwrap();
    let tf = TransferFunction {
        colors: vec![(0.0, [0.23, 0.30, 0.75]), (0.5, [0.87, 0.87, 0.87]), (1.0, [0.71, 0.02, 0.15])],
        opacities: vec![
            (0.0, 0.0), (0.22, 0.0), (0.25, 0.6), (0.28, 0.0), (0.48, 0.0), (0.5, 0.7),
            (0.52, 0.0), (0.72, 0.0), (0.75, 0.8), (0.78, 0.0), (1.0, 0.0),
        ],
        domain: (0.0, 1.0),
    };
    let mut tf = tf;
    if std::env::var("EMPTY").is_ok() {
        tf.opacities = vec![(0.0, 0.0), (1.0, 0.0)];
    }
    let table = tf.bake(1024, 0.5).unwrap();
    let cells = MacrocellGrid::build(&view);
    let classes = cells.classify(&table);
    let el = 30f64.to_radians();
    let cam = Camera {
        position: Vec3::new(0.0, -7.0 * el.cos(), 7.0 * el.sin()),
        focal_point: Vec3::new(0.0, 0.0, 0.0),
        view_up: Vec3::new(0.0, 0.0, 1.0),
        projection: Projection::Perspective { fov_deg: 30.0 },
    };
    let mut params = RenderParams::new(cam, size, size);
    params.early_termination = std::env::var("EXACT").is_err().then_some(0.99);
    params.shading = std::env::var("SHADE").is_ok().then(Default::default);
    if let Ok(t) = std::env::var("TILE") {
        let t: u32 = t.parse().expect("TILE is a number");
        params.tile = Some([t, t]);
    }
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    let prep = Prepared { cells: &cells, table: &table, classes: &classes, bricked: None, visible: None, preint: None };
    for _ in 0..reps {
        let t = Instant::now();
        let (img, stats) = pool.install(|| render(&brick, &prep, &params, &Control::default())).unwrap();
        let dt = t.elapsed().as_secs_f64();
        println!(
            "{n}^3 at {size}^2, {threads} threads: {:.1} ms, {} samples, {:.1} M samples/s/thread, bbox {:?}",
            dt * 1e3,
            stats.samples,
            stats.samples as f64 / dt / threads as f64 / 1e6,
            img.bbox
        );
    }
}

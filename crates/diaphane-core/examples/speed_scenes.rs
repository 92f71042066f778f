//! The two scenes of the CPU speed work (issue 15) without Python, for `perf`:
//! scene A (Marschner–Lobb 256³, the transfer function, perspective 30°,
//! 7 units away at 30° elevation, an orbit of azimuths) and the benches/bench_vtk.py
//! scene (three narrow opacity bands).  Prints the median wall and CPU time per
//! azimuth and a hash of each image (equal images, equal hashes).
//!
//! cargo run --profile profiling --example speed_scenes -p diaphane-core -- \
//!     [a|bench] [size] [threads] [reps] [azimuths, e.g. 0,45,90]   (SHADE=1 for shading)
//!
//! Other switches (environment): BRICKS=1 the bricked copy, NOSKIP=1 no empty-space
//! skipping, NOET=1 no early termination, EMPTY=1 a fully transparent transfer
//! function, FULL=1 a faint constant opacity (every sample composited), N=edge the volume's size (256), TILE=WxH a fixed tile shape, STEP=s the
//! lattice step in voxels (0.5), PREINT=1 pre-integrated segments.

use std::time::Instant;

use diaphane_core::cpu::{render, Control, Prepared, RenderParams};
use diaphane_core::geom::Vec3;
use diaphane_core::grid::bricks::{BrickedVolume, VisibleCells};
use diaphane_core::grid::macrocell::MacrocellGrid;
use diaphane_core::grid::volume::{Brick, StridedView};
use diaphane_core::scene::camera::{Camera, Projection};
use diaphane_core::scene::preint::PreTable;
use diaphane_core::scene::shading::Shading;
use diaphane_core::scene::transfer::TransferFunction;

fn marschner_lobb(n: usize) -> Vec<f32> {
    let mut data = vec![0f32; n * n * n];
    let c = |i: usize| -1.0 + 2.0 * i as f64 / (n - 1) as f64;
    let pi = std::f64::consts::PI;
    for k in 0..n {
        for j in 0..n {
            for i in 0..n {
                let (x, y, z) = (c(i), c(j), c(k));
                let r = (x * x + y * y).sqrt();
                let rho_r = (2.0 * pi * 6.0 * (pi * r / 2.0).cos()).cos();
                data[(k * n + j) * n + i] = ((1.0 - (pi * z / 2.0).sin() + 0.25 * (1.0 + rho_r)) / 2.5) as f32;
            }
        }
    }
    data
}

fn scene_tf(name: &str) -> TransferFunction {
    if name == "bench" {
        let mut op = vec![(0.0, 0.0)];
        for (c, a) in [(0.30, 0.55f32), (0.50, 0.75), (0.70, 0.65)] {
            op.extend([(c - 0.02, 0.0), (c, a), (c + 0.02, 0.0)]);
        }
        op.push((1.0, 0.0));
        TransferFunction {
            colors: vec![
                (0.0, [0.10, 0.20, 0.90]),
                (0.3, [0.10, 0.70, 1.00]),
                (0.5, [0.95, 0.95, 0.85]),
                (0.7, [1.00, 0.55, 0.10]),
                (1.0, [0.85, 0.10, 0.10]),
            ],
            opacities: op,
            domain: (0.0, 1.0),
        }
    } else {
        TransferFunction {
            colors: vec![(0.0, [0.23, 0.30, 0.75]), (0.5, [0.87, 0.87, 0.87]), (1.0, [0.71, 0.02, 0.15])],
            opacities: vec![(0.0, 0.0), (0.40, 0.0), (0.50, 0.20), (0.60, 0.0), (0.85, 0.0), (1.0, 0.05)],
            domain: (0.0, 1.0),
        }
    }
}

/// CPU time of every thread of this process so far, ns (Linux schedstat): on a
/// loaded machine the time a frame spent on a CPU says more than its wall time.
fn cpu_ns() -> u64 {
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else { return 0 };
    tasks
        .filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("schedstat")).ok())
        .filter_map(|s| s.split_whitespace().next()?.parse::<u64>().ok())
        .sum()
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let scene = args.first().map(String::as_str).unwrap_or("a").to_string();
    let num = |i: usize, d: usize| args.get(i).map(|a| a.parse().expect("a number")).unwrap_or(d);
    let (size, threads, reps) = (num(1, 512) as u32, num(2, 1), num(3, 3));
    let azimuths: Vec<f64> = match args.get(4) {
        Some(s) => s.split(',').map(|a| a.parse().expect("azimuths in degrees")).collect(),
        None => (0..8).map(|i| 45.0 * i as f64).collect(),
    };
    let n: usize = std::env::var("N").map(|v| v.parse().expect("N: the volume's edge in voxels")).unwrap_or(256);
    let data = marschner_lobb(n);
    let s = 2.0 / (n - 1) as f64;
    let view = StridedView::from_slice(&data, [n, n, n]).unwrap();
    let brick = Brick::whole(view, [s; 3], [-1.0; 3]).unwrap();
    let step: f64 = std::env::var("STEP").map(|v| v.parse().expect("STEP: the step in voxels")).unwrap_or(0.5);
    let mut tf = scene_tf(&scene);
    if std::env::var("EMPTY").is_ok() {
        tf.opacities = vec![(0.0, 0.0), (1.0, 0.0)];
    }
    if std::env::var("FULL").is_ok() {
        tf.opacities = vec![(0.0, 0.002), (1.0, 0.002)];
    }
    let table = tf.bake(1024, step).unwrap();
    let cells = MacrocellGrid::build(&view);
    let classes = cells.classify(&table);
    let bricked = std::env::var("BRICKS").is_ok().then(|| {
        let t = Instant::now();
        let b = BrickedVolume::build(&view);
        eprintln!("bricked copy: {:.1} ms, {} MB", t.elapsed().as_secs_f64() * 1e3, BrickedVolume::bytes_for([n; 3]) >> 20);
        b
    });
    let visible = bricked.as_ref().filter(|_| std::env::var("VISIBLE").is_ok()).and_then(|b| {
        let t = Instant::now();
        let v = VisibleCells::build(b, table.opaque_ranges()?);
        eprintln!("visible cells: {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
        Some(v)
    });
    let pre = std::env::var("PREINT")
        .is_ok()
        .then(|| PreTable::build(&tf, diaphane_core::scene::preint::PREINT_SIZE, step).unwrap());
    let prep =
        Prepared { cells: &cells, table: &table, classes: &classes, bricked: bricked.as_ref(), visible: visible.as_ref(), preint: pre.as_ref() };
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    let el = 30f64.to_radians();
    let (mut total, mut total_cpu) = (0.0, 0.0);
    for az in azimuths {
        let a = az.to_radians();
        let cam = Camera {
            position: Vec3::new(7.0 * el.cos() * a.sin(), -7.0 * el.cos() * a.cos(), 7.0 * el.sin()),
            focal_point: Vec3::new(0.0, 0.0, 0.0),
            view_up: Vec3::new(0.0, 0.0, 1.0),
            projection: Projection::Perspective { fov_deg: 30.0 },
        };
        let mut params = RenderParams::new(cam, size, size);
        params.step = step;
        params.preintegrated = pre.is_some();
        params.skipping = std::env::var("NOSKIP").is_err();
        if let Ok(t) = std::env::var("TILE") {
            let v: Vec<u32> = t.split('x').map(|x| x.parse().expect("TILE: WxH in pixels, e.g. 16x16")).collect();
            assert!(v.len() == 2 && v[0] > 0 && v[1] > 0, "TILE: WxH in pixels, e.g. 16x16");
            params.tile = Some([v[0], v[1]]);
        }
        if std::env::var("NOET").is_ok() {
            params.early_termination = None;
        }
        params.shading = std::env::var("SHADE")
            .is_ok()
            .then_some(Shading { ambient: 0.1, diffuse: 0.7, specular: 0.2, shininess: 10.0 });
        let (mut times, mut cpu) = (Vec::new(), Vec::new());
        let (mut samples, mut hash) = (0, 0u64);
        for _ in 0..reps {
            let (t, c) = (Instant::now(), cpu_ns());
            let (img, stats) = pool.install(|| render(&brick, &prep, &params, &Control::default())).unwrap();
            times.push(t.elapsed().as_secs_f64());
            cpu.push((cpu_ns() - c) as f64 * 1e-9);
            samples = stats.samples;
            if let diaphane_core::image::PartialData::Color(c) = &img.data {
                // FNV-1a of the pixels' bits: equal images print equal hashes
                hash = c.iter().fold(0xcbf29ce484222325, |h, v| (h ^ v.to_bits() as u64).wrapping_mul(0x100000001b3));
            }
        }
        times.sort_by(|a, b| a.partial_cmp(b).unwrap());
        cpu.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let (med, med_cpu) = (times[times.len() / 2], cpu[cpu.len() / 2]);
        total += med;
        total_cpu += med_cpu;
        println!("{scene} az {az:5.1} {size}^2 {threads} thr: {:8.1} ms (cpu {:8.1} ms), {:.2} M samples, image {hash:016x}", med * 1e3, med_cpu * 1e3, samples as f64 / 1e6);
    }
    println!("total {:.1} ms cpu {:.1} ms", total * 1e3, total_cpu * 1e3);
}

//! The tetrahedral mesh: points, cells, values, and what the visibility graph
//! needs of its topology (the cell across each face, the boundary faces, and
//! whether the mesh is convex).
//!
//! Every tetrahedron is stored positively oriented:
//! `(p1 - p0) × (p2 - p0) · (p3 - p0) > 0`, VTK's convention.  Face `f` is the
//! face opposite vertex `f`; [`FACES`] lists its vertices in the order whose
//! right-hand normal points out of the cell.

use rayon::prelude::*;

use super::predicates::orient3d;
use crate::error::{invalid, Result};

/// No cell: the far side of a boundary face.
pub const NONE: u32 = u32::MAX;

/// The vertices of face `f` (opposite vertex `f`), ordered so that their
/// right-hand normal points outwards.
pub const FACES: [[usize; 3]; 4] = [[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]];

/// The six edges as pairs of local vertex indices.
pub const EDGES: [[usize; 2]; 6] = [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]];

/// The scalar field: one value per point (linear in each tetrahedron) or one
/// per tetrahedron (constant in it).
#[derive(Debug, Clone, PartialEq)]
pub enum Values {
    Point(Vec<f32>),
    Cell(Vec<f32>),
}

#[derive(Debug, Clone)]
pub struct TetMesh {
    pub points: Vec<[f64; 3]>,
    pub tets: Vec<[u32; 4]>,
    pub values: Values,
    /// The cell across each face, or [`NONE`].
    pub neighbours: Vec<[u32; 4]>,
    /// Boundary faces as (cell, face).
    pub boundary: Vec<(u32, u8)>,
    /// Convex: one closed boundary surface, convex at every edge.  Rays then
    /// enter and leave the mesh once and face adjacency orders every ray.
    pub convex: bool,
    /// Faces shared by more than two cells (overlapping cells), counted.
    pub overshared_faces: usize,
    pub lo: [f64; 3],
    pub hi: [f64; 3],
}

impl TetMesh {
    /// Check and orient the cells, then find face adjacency and the boundary.
    pub fn new(points: Vec<[f64; 3]>, mut tets: Vec<[u32; 4]>, values: Values) -> Result<TetMesh> {
        let n = points.len();
        if tets.is_empty() {
            return invalid("a mesh needs at least one tetrahedron");
        }
        if n > u32::MAX as usize - 1 || tets.len() > u32::MAX as usize - 1 {
            return invalid(format!("{} points and {} cells exceed the 2^32 indices of a mesh", n, tets.len()));
        }
        if let Some(i) = points.iter().position(|p| !p.iter().all(|c| c.is_finite())) {
            return invalid(format!("point {i} is not finite: {:?}", points[i]));
        }
        match &values {
            Values::Point(v) if v.len() != n => {
                return invalid(format!("{} point values for {} points", v.len(), n));
            }
            Values::Cell(v) if v.len() != tets.len() => {
                return invalid(format!("{} cell values for {} cells", v.len(), tets.len()));
            }
            _ => {}
        }
        let check: Result<()> = tets.par_iter_mut().enumerate().try_for_each(|(i, t)| {
            for &v in t.iter() {
                if v as usize >= n {
                    return invalid(format!("cell {i} refers to point {v} but the mesh has {n} points"));
                }
            }
            if (0..4).any(|a| (a + 1..4).any(|b| t[a] == t[b])) {
                return invalid(format!("cell {i} repeats a vertex: {t:?}"));
            }
            let p = |k: usize| points[t[k] as usize];
            if orient3d(p(1), p(2), p(3), p(0)) < 0 {
                t.swap(2, 3);
            }
            Ok(())
        });
        check?;
        let (lo, hi) = points.par_iter().fold(
            || ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]),
            |(mut lo, mut hi), p| {
                for a in 0..3 {
                    lo[a] = lo[a].min(p[a]);
                    hi[a] = hi[a].max(p[a]);
                }
                (lo, hi)
            },
        ).reduce(
            || ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]),
            |a, b| {
                let mut r = a;
                for k in 0..3 {
                    r.0[k] = a.0[k].min(b.0[k]);
                    r.1[k] = a.1[k].max(b.1[k]);
                }
                r
            },
        );
        let (neighbours, boundary, overshared) = adjacency(&tets);
        let mut mesh = TetMesh {
            points,
            tets,
            values,
            neighbours,
            boundary,
            convex: false,
            overshared_faces: overshared,
            lo,
            hi,
        };
        mesh.convex = overshared == 0 && boundary_is_convex(&mesh);
        Ok(mesh)
    }

    pub fn len(&self) -> usize {
        self.tets.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tets.is_empty()
    }

    /// The value at local vertex `k` of cell `t` (the cell's value for cell data).
    #[inline(always)]
    pub fn value(&self, t: usize, k: usize) -> f32 {
        match &self.values {
            Values::Point(v) => v[self.tets[t][k] as usize],
            Values::Cell(v) => v[t],
        }
    }

    /// The least and greatest value of cell `t` (NaN when one is NaN).
    #[inline]
    pub fn value_bounds(&self, t: usize) -> (f64, f64) {
        match &self.values {
            Values::Point(v) => {
                let q = self.tets[t].map(|i| v[i as usize] as f64);
                if q.iter().any(|x| x.is_nan()) {
                    return (f64::NAN, f64::NAN);
                }
                (q[0].min(q[1]).min(q[2].min(q[3])), q[0].max(q[1]).max(q[2].max(q[3])))
            }
            Values::Cell(v) => (v[t] as f64, v[t] as f64),
        }
    }

    /// Whether any value of the cell is NaN (the cell is then transparent).
    pub fn has_nan(&self, t: usize) -> bool {
        match &self.values {
            Values::Point(v) => self.tets[t].iter().any(|&i| v[i as usize].is_nan()),
            Values::Cell(v) => v[t].is_nan(),
        }
    }

    /// Finite (min, max) of the values, or None when none is finite.
    pub fn value_range(&self) -> Option<(f32, f32)> {
        let v = match &self.values {
            Values::Point(v) | Values::Cell(v) => v,
        };
        let (lo, hi) = v
            .par_iter()
            .filter(|x| x.is_finite())
            .fold(|| (f32::INFINITY, f32::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)))
            .reduce(|| (f32::INFINITY, f32::NEG_INFINITY), |a, b| (a.0.min(b.0), a.1.max(b.1)));
        (lo <= hi).then_some((lo, hi))
    }
}

/// Sorted vertex triple of face `f` of `t`.
fn face_key(t: &[u32; 4], f: usize) -> [u32; 3] {
    let mut k = [t[FACES[f][0]], t[FACES[f][1]], t[FACES[f][2]]];
    k.sort_unstable();
    k
}

type Adjacency = (Vec<[u32; 4]>, Vec<(u32, u8)>, usize);

fn adjacency(tets: &[[u32; 4]]) -> Adjacency {
    let mut faces: Vec<([u32; 3], u32, u8)> = tets
        .par_iter()
        .enumerate()
        .flat_map_iter(|(i, t)| (0..4).map(move |f| (face_key(t, f), i as u32, f as u8)))
        .collect();
    faces.par_sort_unstable();
    let mut neighbours = vec![[NONE; 4]; tets.len()];
    let mut boundary = Vec::new();
    let mut overshared = 0usize;
    let mut i = 0;
    while i < faces.len() {
        let mut j = i + 1;
        while j < faces.len() && faces[j].0 == faces[i].0 {
            j += 1;
        }
        if j - i == 2 {
            let (a, fa) = (faces[i].1, faces[i].2);
            let (b, fb) = (faces[i + 1].1, faces[i + 1].2);
            neighbours[a as usize][fa as usize] = b;
            neighbours[b as usize][fb as usize] = a;
        } else {
            // a face of one cell is on the boundary; one shared by three or
            // more cells means overlapping cells: each copy is treated as
            // boundary, so the gaps between them are ordered per pixel
            if j - i > 2 {
                overshared += 1;
            }
            for f in &faces[i..j] {
                boundary.push((f.1, f.2));
            }
        }
        i = j;
    }
    boundary.sort_unstable();
    (neighbours, boundary, overshared)
}

/// One closed boundary surface (each boundary edge in exactly two boundary
/// faces, all faces connected through edges) that is convex at every edge.
fn boundary_is_convex(mesh: &TetMesh) -> bool {
    let nb = mesh.boundary.len();
    let corners = |i: usize| {
        let (t, f) = mesh.boundary[i];
        let tv = &mesh.tets[t as usize];
        FACES[f as usize].map(|k| tv[k])
    };
    let mut edges: Vec<(u32, u32, u32)> = (0..nb)
        .flat_map(|i| {
            let c = corners(i);
            (0..3).map(move |k| {
                let (a, b) = (c[k], c[(k + 1) % 3]);
                (a.min(b), a.max(b), i as u32)
            })
        })
        .collect();
    edges.par_sort_unstable();
    let mut parent: Vec<u32> = (0..nb as u32).collect();
    fn find(p: &mut [u32], mut x: u32) -> u32 {
        while p[x as usize] != x {
            p[x as usize] = p[p[x as usize] as usize];
            x = p[x as usize];
        }
        x
    }
    let pt = |v: u32| mesh.points[v as usize];
    let mut i = 0;
    while i < edges.len() {
        let key = (edges[i].0, edges[i].1);
        let mut j = i + 1;
        while j < edges.len() && (edges[j].0, edges[j].1) == key {
            j += 1;
        }
        if j - i != 2 {
            return false; // an open or non-manifold boundary edge
        }
        let (f1, f2) = (edges[i].2 as usize, edges[i + 1].2 as usize);
        i = j;
        // the vertex of each face off the shared edge must not lie outside the
        // other face's plane (the inner side is positive, see the tests)
        let (c1, c2) = (corners(f1), corners(f2));
        for (a, b) in [(c1, c2), (c2, c1)] {
            let off = *b.iter().find(|&&v| v != key.0 && v != key.1).expect("a triangle has a third vertex");
            if orient3d(pt(a[0]), pt(a[1]), pt(a[2]), pt(off)) < 0 {
                return false;
            }
        }
        let (r1, r2) = (find(&mut parent, f1 as u32), find(&mut parent, f2 as u32));
        parent[r1 as usize] = r2;
    }
    let root = find(&mut parent, 0);
    (0..nb as u32).all(|i| find(&mut parent, i) == root)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A box [0,1]^3 of `n`^3 cubes, six tetrahedra each (Kuhn), with values f(p).
    pub fn cube_mesh(n: usize, f: impl Fn([f64; 3]) -> f32) -> TetMesh {
        let idx = |i: usize, j: usize, k: usize| ((k * (n + 1) + j) * (n + 1) + i) as u32;
        let mut points = Vec::new();
        for k in 0..=n {
            for j in 0..=n {
                for i in 0..=n {
                    points.push([i as f64 / n as f64, j as f64 / n as f64, k as f64 / n as f64]);
                }
            }
        }
        let mut tets = Vec::new();
        for k in 0..n {
            for j in 0..n {
                for i in 0..n {
                    let c = |a: usize, b: usize, d: usize| idx(i + a, j + b, k + d);
                    let (v0, v7) = (c(0, 0, 0), c(1, 1, 1));
                    for path in [[(1, 0, 0), (1, 1, 0)], [(1, 0, 0), (1, 0, 1)], [(0, 1, 0), (1, 1, 0)],
                                 [(0, 1, 0), (0, 1, 1)], [(0, 0, 1), (1, 0, 1)], [(0, 0, 1), (0, 1, 1)]] {
                        tets.push([v0, c(path[0].0, path[0].1, path[0].2), c(path[1].0, path[1].1, path[1].2), v7]);
                    }
                }
            }
        }
        let values = Values::Point(points.iter().map(|&p| f(p)).collect());
        TetMesh::new(points, tets, values).unwrap()
    }

    #[test]
    fn cube_is_convex_and_closed() {
        let m = cube_mesh(3, |p| p[0] as f32);
        assert_eq!(m.len(), 27 * 6);
        assert!(m.convex);
        assert_eq!(m.boundary.len(), 6 * 9 * 2);
        for (t, nb) in m.neighbours.iter().enumerate() {
            for (f, &o) in nb.iter().enumerate() {
                if o != NONE {
                    assert!(m.neighbours[o as usize].contains(&(t as u32)), "{t} face {f}");
                }
            }
        }
        for t in &m.tets {
            let p = |k: usize| m.points[t[k] as usize];
            assert_eq!(orient3d(p(1), p(2), p(3), p(0)), 1);
        }
    }

    #[test]
    fn removing_a_cell_breaks_convexity() {
        let m = cube_mesh(3, |p| p[0] as f32);
        let mut tets = m.tets.clone();
        tets.remove(13 * 6 + 2); // a cell at the centre: an inner hole
        let h = TetMesh::new(m.points.clone(), tets, m.values.clone()).unwrap();
        assert!(!h.convex);
        assert_eq!(h.boundary.len(), m.boundary.len() + 4);
    }

    #[test]
    fn bad_cells_are_named() {
        let pts = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let e = TetMesh::new(pts.clone(), vec![[0, 1, 2, 7]], Values::Point(vec![0.0; 4])).unwrap_err();
        assert!(e.to_string().contains("point 7"), "{e}");
        let e = TetMesh::new(pts.clone(), vec![[0, 1, 1, 3]], Values::Point(vec![0.0; 4])).unwrap_err();
        assert!(e.to_string().contains("repeats"), "{e}");
        let e = TetMesh::new(pts, vec![[0, 1, 2, 3]], Values::Cell(vec![0.0; 2])).unwrap_err();
        assert!(e.to_string().contains("2 cell values"), "{e}");
        let m = TetMesh::new(
            vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            vec![[0, 2, 1, 3]],
            Values::Cell(vec![1.0]),
        )
        .unwrap();
        assert_eq!(m.tets[0], [0, 2, 3, 1], "oriented positively");
        assert!(m.convex);
    }
}

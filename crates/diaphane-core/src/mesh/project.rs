//! Projection of one tetrahedron onto the pixels it covers, and the ray
//! segment through it at each.
//!
//! Points are taken into camera coordinates once per frame: `(x, y, z)` along
//! the image's right, up and viewing directions, relative to the eye (the
//! orthographic start plane's centre).  The ray of a pixel is `(X, Y)`, exactly
//! the values [`crate::scene::camera::RayFrame::ray`] scales its right and up vectors by: direction
//! `(X, Y, 1)` from the eye (perspective) or the line through `(X, Y, 0)`
//! along `z` (orthographic).
//!
//! Which side of an edge `p → q` a ray passes is the sign of one determinant:
//! `det[(X, Y, 1); p; q]` (perspective: the rays are lines through the eye) or
//! `orient2d(p, q, (X, Y))` (orthographic).  It is evaluated with the vertices
//! in global index order and exactly ([`super::predicates`]), and where it is
//! exactly zero the pixel is moved by an infinitesimal `(ε, ε²)` (symbolic
//! perturbation).  So two cells sharing an edge agree for every pixel, a pixel
//! whose centre lies on a shared edge or face belongs to exactly one side, and
//! the cells a ray crosses tile it with no gap and no overlap.  A face is
//! crossed when the ray passes its three edges the same way round; which way
//! says whether it is entered or left.  The crossing's barycentric
//! coordinates are the three edge values (for the line through the eye,
//! `det[d; q; r] : det[d; r; p] : det[d; p; q]`), summed in global order, so a
//! face shared by two cells gives both the same `t` and the same value.

use super::predicates::{det3_exact, orient2d_exact, sign_det2, ERR2, ERR3};
use super::tetra::{TetMesh, EDGES, FACES};
pub(crate) use super::view::View;
use crate::image::Rect;

/// What a cell's edges all return for the sign of a ray's side: the face is
/// left (exit) when its three outward-oriented edge values have this sign.
pub(crate) const EXIT_SIGN: i8 = -1;
const NO_FACE: u8 = 4;

/// `EDGE_OF[i][j]`: the local edge joining local vertices `i` and `j`.
const EDGE_OF: [[usize; 4]; 4] = [[9, 0, 1, 2], [0, 9, 3, 4], [1, 3, 9, 5], [2, 4, 5, 9]];

/// Per face, its three cycle edges as (local edge, +1 when the cycle runs
/// from the edge's first to its second vertex).
const FACE_EDGES: [[(usize, i8); 3]; 4] = face_edges();

const fn face_edges() -> [[(usize, i8); 3]; 4] {
    let mut out = [[(0usize, 0i8); 3]; 4];
    let mut f = 0;
    while f < 4 {
        let mut k = 0;
        while k < 3 {
            let a = FACES[f][k];
            let b = FACES[f][(k + 1) % 3];
            let e = EDGE_OF[a][b];
            out[f][k] = (e, if a < b { 1 } else { -1 });
            k += 1;
        }
        f += 1;
    }
    out
}

/// The entered and the left face for each pattern of the six edge signs
/// (bit `e` set: local edge `e`, first vertex to second, has a positive value).
static FACE_TABLE: [(u8, u8); 64] = face_table();

const fn face_table() -> [(u8, u8); 64] {
    let mut out = [(NO_FACE, NO_FACE); 64];
    let mut pat = 0;
    while pat < 64 {
        let mut signs = [0i8; 6];
        let mut e = 0;
        while e < 6 {
            signs[e] = if pat & (1 << e) != 0 { 1 } else { -1 };
            e += 1;
        }
        out[pat] = faces_of(&signs);
        pat += 1;
    }
    out
}

/// Entered and left face for edge signs in `{-1, 0, 1}` (0: a degenerate edge,
/// whose faces no ray crosses).
const fn faces_of(signs: &[i8; 6]) -> (u8, u8) {
    let (mut entry, mut exit) = (NO_FACE, NO_FACE);
    let mut f = 0;
    while f < 4 {
        let mut all = [0i8; 3];
        let mut k = 0;
        while k < 3 {
            let (e, d) = FACE_EDGES[f][k];
            all[k] = signs[e] * d;
            k += 1;
        }
        if all[0] != 0 && all[0] == all[1] && all[1] == all[2] {
            if all[0] == EXIT_SIGN {
                if exit == NO_FACE {
                    exit = f as u8;
                }
            } else if entry == NO_FACE {
                entry = f as u8;
            }
        }
        f += 1;
    }
    (entry, exit)
}

/// One edge's side function, vertices in global order.
#[derive(Clone, Copy, Default)]
struct Edge {
    p: [f64; 3],
    q: [f64; 3],
    /// Perspective: the minors of `(p, q)` and their permanents.
    m: [f64; 3],
    perm: [f64; 3],
    /// The local edge runs against global order.
    flip: bool,
}

impl Edge {
    fn new(p: [f64; 3], q: [f64; 3], flip: bool) -> Edge {
        Edge {
            p,
            q,
            m: [p[1] * q[2] - p[2] * q[1], p[0] * q[2] - p[2] * q[0], p[0] * q[1] - p[1] * q[0]],
            perm: [
                (p[1] * q[2]).abs() + (p[2] * q[1]).abs(),
                (p[0] * q[2]).abs() + (p[2] * q[0]).abs(),
                (p[0] * q[1]).abs() + (p[1] * q[0]).abs(),
            ],
            flip,
        }
    }

    /// The edge's side function on the pixel row `y`: its value along the row is
    /// linear in `X`, so the parts that depend on `y` alone are computed once.
    /// Every caller goes through this, so all cells compute the same numbers.
    /// `xmax` bounds `|X|` over the pixels the row will be asked about: the
    /// error bound of the floating-point value is taken there once for the
    /// row (a larger bound only sends more pixels to the exact predicate,
    /// whose sign the filter's agrees with).
    #[inline(always)]
    fn row<const ORTHO: bool>(&self, y: f64, xmax: f64) -> RowEdge {
        if ORTHO {
            // orient2d(p, q, (x, y)) = (px - x)(qy - y) - (py - y)(qx - x)
            RowEdge { a: self.q[1] - y, b: self.p[1] - y, bound: 0.0, y }
        } else {
            // x m0 + (m2 - y m1), bounded by ERR3 times its permanent
            RowEdge {
                a: self.m[0],
                b: self.m[2] - y * self.m[1],
                bound: xmax * (ERR3 * self.perm[0]) + ERR3 * (y.abs() * self.perm[1] + self.perm[2]),
                y,
            }
        }
    }

    /// The side value in global order and whether its floating-point sign is
    /// sure (the filter of [`Self::side`], which then returns that value).
    #[inline(always)]
    fn side_fast<const ORTHO: bool>(&self, r: &RowEdge, x: f64) -> (f64, bool) {
        if ORTHO {
            let l = (self.p[0] - x) * r.a;
            let rr = r.b * (self.q[0] - x);
            let v = l - rr;
            (v, v.abs() > ERR2 * (l.abs() + rr.abs()))
        } else {
            let v = x * r.a + r.b;
            (v, v.abs() > r.bound)
        }
    }

    /// The side value in global order and its exact, perturbed sign, at `x`
    /// on the row `r` (from [`Self::row`]).
    #[inline(always)]
    fn side<const ORTHO: bool>(&self, r: &RowEdge, x: f64) -> (f64, i8) {
        let (v, sure) = self.side_fast::<ORTHO>(r, x);
        if sure {
            return (v, if v > 0.0 { 1 } else { -1 });
        }
        if ORTHO {
            let s = orient2d_exact([self.p[0], self.p[1]], [self.q[0], self.q[1]], [x, r.y]);
            if s != 0 {
                return (v, s as i8);
            }
            // perturb the pixel by (eps, eps^2): X grows, Y falls
            let dy = self.p[1] - self.q[1];
            let dx = self.p[0] - self.q[0];
            (0.0, if dy != 0.0 { dy.signum() as i8 } else { dx.signum() as i8 * (dx != 0.0) as i8 })
        } else {
            self.side_slow(v, x, r.y)
        }
    }

    #[cold]
    fn side_slow(&self, v: f64, x: f64, y: f64) -> (f64, i8) {
        let s = det3_exact([x, y, 1.0], self.p, self.q);
        if s != 0 {
            return (v, s as i8);
        }
        let (p, q) = (self.p, self.q);
        let s0 = sign_det2(p[1], p[2], q[1], q[2]);
        if s0 != 0 {
            return (0.0, s0 as i8);
        }
        (0.0, sign_det2(p[0], p[2], q[0], q[2]) as i8)
    }
}

/// An edge's side function restricted to one pixel row.
#[derive(Clone, Copy, Default)]
struct RowEdge {
    a: f64,
    b: f64,
    /// Perspective: the filter's error bound for every `|X| <= xmax`.
    bound: f64,
    y: f64,
}

/// A ray's piece inside one cell: parameters along the ray (depths), values
/// at its ends, and its world length.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Segment {
    pub t0: f64,
    pub t1: f64,
    pub v0: f64,
    pub v1: f64,
    pub length: f64,
}

impl Segment {
    /// The part of the segment within the depths `[lo, hi]` (None when it
    /// has none of positive length); the value is linear in depth along the
    /// ray, so the new ends' values and the length follow by interpolation.
    #[inline(always)]
    pub fn clipped(self, (lo, hi): (f64, f64)) -> Option<Segment> {
        if self.t0 >= lo && self.t1 <= hi {
            return Some(self);
        }
        let (a, b) = (self.t0.max(lo), self.t1.min(hi));
        if !(a < b) {
            return None;
        }
        let d = self.t1 - self.t0;
        let (fa, fb) = ((a - self.t0) / d, (b - self.t0) / d);
        let dv = self.v1 - self.v0;
        Some(Segment { t0: a, t1: b, v0: self.v0 + dv * fa, v1: self.v0 + dv * fb, length: self.length * (fb - fa) })
    }
}

/// One cell made ready to rasterize.
pub(crate) struct CellRaster {
    p: [[f64; 3]; 4],
    val: [f64; 4],
    edges: [Edge; 6],
    /// Per face, what [`Self::crossing`] reads for its vertices `a, b, c`
    /// in global index order: the edges `b c`, `a c`, `a b`, and the
    /// vertices' depths and values, gathered once per cell.
    face_edge: [[u8; 3]; 4],
    face_z: [[f64; 3]; 4],
    face_v: [[f64; 3]; 4],
    /// Bit `e`: local edge `e` runs against global order.
    flips: u8,
    ortho: bool,
}

impl CellRaster {
    #[inline]
    pub fn new(view: &View, mesh: &TetMesh, t: usize) -> CellRaster {
        let gid = mesh.tets[t];
        let p = gid.map(|g| view.cam[g as usize]);
        let val = [0, 1, 2, 3].map(|k| mesh.value(t, k) as f64);
        let mut edges = [Edge::default(); 6];
        for (e, &[i, j]) in EDGES.iter().enumerate() {
            edges[e] = if gid[i] < gid[j] { Edge::new(p[i], p[j], false) } else { Edge::new(p[j], p[i], true) };
        }
        let sorted = [0, 1, 2, 3].map(|f| {
            let mut v = FACES[f];
            v.sort_unstable_by_key(|&k| gid[k]);
            v
        });
        let face_edge = sorted.map(|[a, b, c]| [EDGE_OF[b][c] as u8, EDGE_OF[a][c] as u8, EDGE_OF[a][b] as u8]);
        let face_z = sorted.map(|f| f.map(|k| p[k][2]));
        let face_v = sorted.map(|f| f.map(|k| val[k]));
        let flips = (0..6).fold(0u8, |m, e| m | ((edges[e].flip as u8) << e));
        CellRaster { p, val, edges, face_edge, face_z, face_v, flips, ortho: view.ortho }
    }

    /// The pixels of `view.rect` the cell may cover ([`Self::bbox`], without
    /// setting up the edges).
    #[inline]
    pub fn bbox_of_cell(view: &View, mesh: &TetMesh, t: usize) -> Option<Rect> {
        bbox_of(view, &mesh.tets[t].map(|g| view.cam[g as usize]))
    }

    /// Whether the cell's projection may meet `view.rect` in front of the eye
    /// (what [`Self::bbox`] says, without setting up the edges).
    pub fn visible(view: &View, mesh: &TetMesh, t: usize) -> bool {
        Self::bbox_of_cell(view, mesh, t).is_some()
    }

    /// The pixel rows and, per row, the column runs to test (within `rect`).
    /// `None` when the cell's projection misses `rect`.
    #[inline]
    pub fn bbox(&self, view: &View) -> Option<Rect> {
        bbox_of(view, &self.p)
    }

    /// Call `emit(index in rect, segment)` for every pixel of `view.rect`
    /// whose ray crosses the cell in front of its start.
    #[cfg(test)]
    pub fn raster(&self, view: &View, emit: impl FnMut(usize, Segment)) {
        self.raster_live(view, |_| true, emit)
    }

    /// [`Self::raster`] for the pixels where `live(index in rect)` holds: a
    /// pixel that is already opaque enough (early termination) costs one
    /// test, not its coverage and crossings.
    #[inline(always)]
    pub fn raster_live(&self, view: &View, live: impl Fn(usize) -> bool, emit: impl FnMut(usize, Segment)) {
        if self.ortho {
            self.raster_in::<true>(view, live, emit)
        } else {
            self.raster_in::<false>(view, live, emit)
        }
    }

    #[inline(always)]
    fn raster_in<const ORTHO: bool>(&self, view: &View, live: impl Fn(usize) -> bool, mut emit: impl FnMut(usize, Segment)) {
        self.for_each_pixel::<4, ORTHO>(view, [0, 1, 2, 3], (0, u32::MAX), #[inline(always)] |rows, i, x| {
            if !live(i) {
                return;
            }
            if let Some(seg) = self.segment::<ORTHO>(rows, x) {
                match &view.clip {
                    None => emit(i, seg),
                    Some(c) => {
                        if let Some(seg) = seg.clipped(c[i]) {
                            emit(i, seg)
                        }
                    }
                }
            }
        });
    }

    /// Call `f(index in rect, X, Y)` for every pixel of `view.rect` that the
    /// corners `corners` (all four, or one face's three) may cover: the rows of
    /// the cell's box (those of them in `[rows.0, rows.1)`), in each the run
    /// inside the corners' projected hull (or, for a cell that does not
    /// project, the runs where its faces may be).
    #[inline(always)]
    fn for_each_pixel<const N: usize, const ORTHO: bool>(
        &self,
        view: &View,
        corners: [usize; N],
        rows: (u32, u32),
        mut f: impl FnMut(&[RowEdge; 6], usize, f64),
    ) {
        let Some(mut bb) = self.bbox(view) else { return };
        (bb.y0, bb.y1) = (bb.y0.max(rows.0), bb.y1.min(rows.1));
        let rw = view.rect.width() as usize;
        let projectable = corners.iter().all(|&k| view.projectable(self.p[k]));
        let pix: [(f64, f64); N] = if projectable { corners.map(|k| view.pixel(self.p[k])) } else { [(0.0, 0.0); N] };
        let hull = Hull::new(&pix);
        let mut runs = [(0u32, 0u32); 8];
        for py in bb.y0..bb.y1 {
            let n = if projectable {
                hull.run(py, bb).map_or(0, |r| {
                    runs[0] = r;
                    1
                })
            } else {
                self.face_runs(view, py, &mut runs)
            };
            if n == 0 {
                continue;
            }
            let iy = (py - view.rect.y0) as usize;
            let y = view.ys[iy];
            // X grows with the column, so |X| is largest at a run's ends
            let ax = |px: u32| view.xs[(px - view.rect.x0) as usize].abs();
            let xmax = runs[..n].iter().fold(0.0f64, |m, &(x0, x1)| m.max(ax(x0)).max(ax(x1 - 1)));
            let rows = self.edges.map(|e| e.row::<ORTHO>(y, xmax));
            for &(x0, x1) in &runs[..n] {
                for px in x0..x1 {
                    let ix = (px - view.rect.x0) as usize;
                    f(&rows, iy * rw + ix, view.xs[ix]);
                }
            }
        }
    }

    /// The segment of the ray `(x, y)` in this cell, clipped to the ray's start.
    #[inline(always)]
    fn segment<const ORTHO: bool>(&self, rows: &[RowEdge; 6], x: f64) -> Option<Segment> {
        // the six side values and their filters, without a branch: where
        // every filter holds, each sign is the value's ([`Edge::side`]'s
        // first return), and the pattern's bits are flipped where a local
        // edge runs against global order
        let mut val = [0.0f64; 6];
        let mut raw = 0usize;
        let mut sure = true;
        for e in 0..6 {
            let (v, ok) = self.edges[e].side_fast::<ORTHO>(&rows[e], x);
            val[e] = v;
            raw |= ((v > 0.0) as usize) << e;
            sure &= ok;
        }
        let (entry, exit) = if sure { FACE_TABLE[raw ^ self.flips as usize] } else { self.faces_exact::<ORTHO>(rows, x, &mut val) };
        if exit == NO_FACE {
            return None;
        }
        let (t1, v1) = self.crossing(exit as usize, &val);
        if !(t1 > 0.0) {
            return None;
        }
        let (t0, v0) = if entry == NO_FACE {
            // the ray starts on the cell's boundary: the eye is on one of its
            // edges or vertices (their faces are edge-on, so none is entered)
            (0.0, self.value_at_eye())
        } else {
            let (t, v) = self.crossing(entry as usize, &val);
            if t.is_nan() {
                return None;
            }
            if t < 0.0 {
                // the ray starts inside the cell: its value there, on the
                // segment's line
                (0.0, v + (v1 - v) * (0.0 - t) / (t1 - t))
            } else {
                (t, v)
            }
        };
        let t1 = t1.max(t0);
        let y = rows[0].y;
        let scale = if ORTHO { 1.0 } else { (x * x + y * y + 1.0).sqrt() };
        Some(Segment { t0, t1, v0, v1, length: (t1 - t0) * scale })
    }

    /// Entered and left face where a filter of [`Self::segment`] failed: the
    /// exact signs, perturbed where zero ([`Edge::side`]), and their values.
    #[cold]
    #[inline(never)]
    fn faces_exact<const ORTHO: bool>(&self, rows: &[RowEdge; 6], x: f64, val: &mut [f64; 6]) -> (u8, u8) {
        let mut signs = [0i8; 6];
        let mut pat = 0usize;
        let mut degenerate = false;
        for e in 0..6 {
            let (v, s) = self.edges[e].side::<ORTHO>(&rows[e], x);
            val[e] = v;
            let s = if self.edges[e].flip { -s } else { s };
            signs[e] = s;
            pat |= ((s > 0) as usize) << e;
            degenerate |= s == 0;
        }
        if degenerate { faces_of(&signs) } else { FACE_TABLE[pat] }
    }

    /// The cell's linear field at the eye (the origin of camera coordinates),
    /// from the eye's barycentric coordinates.
    #[cold]
    fn value_at_eye(&self) -> f64 {
        let p = &self.p;
        let d = |a: [f64; 3], b: [f64; 3], c: [f64; 3]| {
            a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0]) + a[2] * (b[0] * c[1] - b[1] * c[0])
        };
        let sub = |u: [f64; 3], o: [f64; 3]| [u[0] - o[0], u[1] - o[1], u[2] - o[2]];
        let o = [0.0; 3];
        // volume of the tetrahedron with vertex k replaced by the eye
        let vol = |q: [[f64; 3]; 4]| d(sub(q[1], q[0]), sub(q[2], q[0]), sub(q[3], q[0]));
        let total = vol(*p);
        if total == 0.0 {
            return self.val.iter().sum::<f64>() / 4.0;
        }
        let mut v = 0.0;
        for k in 0..4 {
            let mut q = *p;
            q[k] = o;
            v += vol(q) / total * self.val[k];
        }
        v
    }

    /// Depth and value where the ray crosses face `f`, from the edge values
    /// in global vertex order (so both cells of the face compute the same).
    #[inline(always)]
    fn crossing(&self, f: usize, val: &[f64; 6]) -> (f64, f64) {
        // the edges b c, a c, a b of the sorted vertices, in global order
        let [ea, eb, ec] = self.face_edge[f];
        let la = val[ea as usize];
        let lb = -val[eb as usize];
        let lc = val[ec as usize];
        let sum = la + lb + lc;
        if sum == 0.0 {
            return (f64::NAN, f64::NAN);
        }
        let inv = 1.0 / sum;
        let (z, v) = (&self.face_z[f], &self.face_v[f]);
        let t = (la * z[0] + lb * z[1] + lc * z[2]) * inv;
        let value = (la * v[0] + lb * v[1] + lc * v[2]) * inv;
        (t, value)
    }

    /// Column runs of row `py` where one of the faces may be crossed, from
    /// the faces' edge values (linear in `X` along a row).  For cells that do
    /// not project (a vertex at or behind the eye's plane).
    fn face_runs(&self, view: &View, py: u32, runs: &mut [(u32, u32); 8]) -> usize {
        let y = view.ys[(py - view.rect.y0) as usize];
        let px_w = 2.0 * view.half_w / view.width as f64;
        let mut n = 0;
        for fe in FACE_EDGES {
            for sign in [1.0f64, -1.0] {
                let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
                for (e, d) in fe {
                    let ed = &self.edges[e];
                    let dir = sign * d as f64 * if ed.flip { -1.0 } else { 1.0 };
                    // dir * (a X + b) > 0
                    let (a, b) = (dir * ed.m[0], dir * (ed.m[2] - y * ed.m[1]));
                    let slack = 1e-9 * (b.abs() + (y * ed.m[1]).abs() + ed.m[2].abs());
                    if a == 0.0 {
                        if b + slack < 0.0 {
                            hi = f64::NEG_INFINITY;
                        }
                        continue;
                    }
                    let r = -b / a;
                    let tol = px_w + slack / a.abs() + 1e-9 * r.abs();
                    if a > 0.0 {
                        lo = lo.max(r - tol);
                    } else {
                        hi = hi.min(r + tol);
                    }
                }
                if lo <= hi {
                    let to_px = |x: f64| (x / view.half_w + 1.0) * 0.5 * view.width as f64;
                    if let Some(r) = pixel_range([to_px(lo), 0.5], [to_px(hi), 0.5], Rect::new(view.rect.x0, 0, view.rect.x1, 1)) {
                        if n < runs.len() {
                            runs[n] = (r.x0, r.x1);
                            n += 1;
                        }
                    }
                }
            }
        }
        merge_runs(runs, n)
    }
}

#[inline]
fn bbox_of(view: &View, p: &[[f64; 3]; 4]) -> Option<Rect> {
    if p.iter().all(|p| p[2] <= 0.0) {
        return None;
    }
    if !p.iter().all(|&p| view.projectable(p)) {
        return Some(view.rect);
    }
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    for &q in p {
        let (u, v) = view.pixel(q);
        lo = [lo[0].min(u), lo[1].min(v)];
        hi = [hi[0].max(u), hi[1].max(v)];
    }
    pixel_range(lo, hi, view.rect)
}

/// Pixels whose centres may lie in `[lo, hi]` (continuous pixel coordinates),
/// within `rect`; `None` when none.
#[inline(always)]
fn pixel_range(lo: [f64; 2], hi: [f64; 2], rect: Rect) -> Option<Rect> {
    let m = |v: f64| 1e-3 + 1e-12 * v.abs();
    let first = |v: f64, a: u32, b: u32| -> u32 {
        let c = (v - 0.5 - m(v)).ceil();
        if c.is_nan() || c <= a as f64 { a } else if c >= b as f64 { b } else { c as u32 }
    };
    let last = |v: f64, a: u32, b: u32| -> u32 {
        let c = (v - 0.5 + m(v)).floor() + 1.0;
        if c.is_nan() || c >= b as f64 { b } else if c <= a as f64 { a } else { c as u32 }
    };
    let r = Rect::new(first(lo[0], rect.x0, rect.x1), first(lo[1], rect.y0, rect.y1), last(hi[0], rect.x0, rect.x1), last(hi[1], rect.y0, rect.y1));
    (!r.is_empty()).then_some(r)
}

/// The projected corners' pairs (at most six), set up once per cell so that
/// each pixel row costs no division.
struct Hull {
    /// Per pair: lowest and highest y, x at the lower end, dx/dy (NaN when
    /// the pair is level within the margin), and its x range.
    pairs: [[f64; 6]; 6],
    n: usize,
}

/// Margin (pixels) by which a row's run is widened: it only has to contain
/// every pixel the exact coverage test may accept.
#[inline(always)]
fn margin(v: f64) -> f64 {
    1e-3 + 1e-12 * v.abs()
}

impl Hull {
    #[inline(always)]
    fn new(pix: &[(f64, f64)]) -> Hull {
        let mut pairs = [[0.0; 6]; 6];
        let mut n = 0;
        for i in 0..pix.len() {
            for j in i + 1..pix.len() {
                let (a, b) = if pix[i].1 <= pix[j].1 { (pix[i], pix[j]) } else { (pix[j], pix[i]) };
                let slope = if b.1 - a.1 <= margin(b.1) { f64::NAN } else { (b.0 - a.0) / (b.1 - a.1) };
                pairs[n] = [a.1, b.1, a.0, slope, a.0.min(b.0), a.0.max(b.0)];
                n += 1;
            }
        }
        Hull { pairs, n }
    }

    /// The column run of row `py` inside the convex hull of the projected points.
    #[inline(always)]
    fn run(&self, py: u32, bb: Rect) -> Option<(u32, u32)> {
        let yc = py as f64 + 0.5;
        let m = margin(yc);
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for &[ylo, yhi, x0, slope, xmin, xmax] in &self.pairs[..self.n] {
            if yc < ylo - m || yc > yhi + m {
                continue;
            }
            if slope.is_nan() {
                lo = lo.min(xmin);
                hi = hi.max(xmax);
            } else {
                let x = (x0 + slope * (yc - ylo)).clamp(xmin, xmax);
                lo = lo.min(x);
                hi = hi.max(x);
            }
        }
        if lo > hi {
            return None;
        }
        let r = pixel_range([lo, yc], [hi, yc], Rect::new(bb.x0, py, bb.x1, py + 1))?;
        Some((r.x0, r.x1))
    }
}

fn merge_runs(runs: &mut [(u32, u32); 8], n: usize) -> usize {
    let r = &mut runs[..n];
    r.sort_unstable();
    let mut m = 0;
    for i in 0..n {
        if m > 0 && r[i].0 <= r[m - 1].1 {
            r[m - 1].1 = r[m - 1].1.max(r[i].1);
        } else {
            r[m] = r[i];
            m += 1;
        }
    }
    m
}

/// One face of a cell, for the boundary's per-pixel crossings.
pub(crate) struct FaceRaster<'c> {
    cell: &'c CellRaster,
    face: usize,
}

impl<'c> FaceRaster<'c> {
    pub fn new(cell: &'c CellRaster, face: usize) -> Self {
        FaceRaster { cell, face }
    }

    /// Call `emit(index in rect, depth, exit)` for every pixel of the rows
    /// `[rows.0, rows.1)` whose ray crosses the face in front of its start.
    pub fn raster(&self, view: &View, rows: (u32, u32), emit: impl FnMut(usize, f64, bool)) {
        if self.cell.ortho {
            self.raster_in::<true>(view, rows, emit)
        } else {
            self.raster_in::<false>(view, rows, emit)
        }
    }

    fn raster_in<const ORTHO: bool>(&self, view: &View, rows: (u32, u32), mut emit: impl FnMut(usize, f64, bool)) {
        let c = self.cell;
        c.for_each_pixel::<3, ORTHO>(view, FACES[self.face], rows, |rows, i, x| {
            let mut val = [0.0f64; 6];
            let mut all = [0i8; 3];
            for (k, &(e, d)) in FACE_EDGES[self.face].iter().enumerate() {
                let (v, s) = c.edges[e].side::<ORTHO>(&rows[e], x);
                val[e] = v;
                all[k] = if c.edges[e].flip { -s } else { s } * d;
            }
            if all[0] == 0 || all[0] != all[1] || all[1] != all[2] {
                return;
            }
            let (t, _) = c.crossing(self.face, &val);
            if t > 0.0 {
                emit(i, t, all[0] == EXIT_SIGN);
            }
        });
    }
}

#[cfg(test)]
#[path = "project_tests.rs"]
mod tests;

//! The visibility graph of a frame: which cells must be drawn before which.
//!
//! **Faces (MPVO).**  Every ray that crosses a face crosses it the same way
//! (from the eye's side of its plane; orthographic: against the view
//! direction), so of two cells sharing a face the one on the eye's side is in
//! front.  The side is the exact sign of the face's orientation seen from the
//! eye ([`super::predicates`]), the same geometry the rasteriser decides
//! coverage by; a face whose plane holds the eye is crossed by no ray and
//! orders nothing.  For a convex mesh this orders every pair of cells a ray
//! meets: consecutive cells along a ray share the face it crosses.
//!
//! **Gaps (non-convex meshes, holes, overlapping parts).**  A ray that leaves
//! the mesh and enters it again meets two cells with no shared face between
//! them.  Those pairs are found exactly, per pixel, as in XMPVO: the boundary
//! faces are rasterised with the same predicates as the cells, each pixel's
//! crossings sorted by depth, and every exit followed by an entry gives an
//! edge `exit cell → entry cell`.  Only the pixels of the frame's rectangle
//! are looked at, which is all a frame needs: the cells a pixel's ray meets
//! are then totally ordered along it by a chain of edges, so two cells drawn
//! at the same time never share a pixel and every valid drawing order gives
//! every pixel the same sequence of segments (the image is independent of the
//! number of threads, bit for bit).
//!
//! **Cycles.**  Face edges can form cycles (the "in front of" relation of a
//! non-Delaunay mesh need not be acyclic).  The scheduler notices when cells
//! remain but none is ready; the strongly connected components of what is
//! left ([`components`]) are then drawn as units whose segments are sorted per
//! pixel by depth, which is exact, and the rest of the graph continues.

use std::sync::atomic::AtomicU32;

use rayon::prelude::*;

use super::predicates::{orient2d, sign_det3};
use super::project::{CellRaster, FaceRaster, View, EXIT_SIGN};
use super::tetra::{TetMesh, FACES, NONE};

/// The graph of one frame over the cells that may cover a pixel of its rectangle.
pub(crate) struct Graph {
    /// Cells whose projection meets the rectangle in front of the eye.
    pub keep: Vec<bool>,
    /// Per cell, bit `f`: face `f` is left by rays into a kept neighbour.
    pub exits: Vec<u8>,
    /// Edges across gaps, by source cell (CSR).
    pub gap_start: Vec<u32>,
    pub gap_to: Vec<u32>,
    /// Unfinished predecessors per cell.
    pub indegree: Vec<AtomicU32>,
    pub sources: Vec<u32>,
    pub kept: usize,
    pub face_edges: usize,
    /// Boundary crossings looked at and the pixels' depth-sorted fragments they gave.
    pub boundary_fragments: usize,
}

impl Graph {
    pub fn build(mesh: &TetMesh, view: &View) -> Graph {
        let m = mesh.len();
        let keep: Vec<bool> = (0..m)
            .into_par_iter()
            .map(|t| CellRaster::visible(view, mesh, t))
            .collect();
        // faces: in-degree from entered faces, successors across left ones
        let (exits, mut indeg): (Vec<u8>, Vec<u32>) = (0..m)
            .into_par_iter()
            .map(|t| {
                if !keep[t] {
                    return (0u8, 0u32);
                }
                let (mut ex, mut ind) = (0u8, 0u32);
                for f in 0..4 {
                    let n = mesh.neighbours[t][f];
                    if n == NONE || !keep[n as usize] {
                        continue;
                    }
                    let s = facing(mesh, view, t, f);
                    if s == EXIT_SIGN as i32 {
                        ex |= 1 << f;
                    } else if s != 0 {
                        ind += 1;
                    }
                }
                (ex, ind)
            })
            .unzip();
        let face_edges = exits.par_iter().map(|e| e.count_ones() as usize).sum();
        let (gap_start, gap_to, boundary_fragments) = if mesh.convex {
            (Vec::new(), Vec::new(), 0)
        } else {
            gap_edges(mesh, view, &keep, &mut indeg)
        };
        let sources = (0..m as u32).into_par_iter().filter(|&t| keep[t as usize] && indeg[t as usize] == 0).collect();
        let kept = keep.par_iter().filter(|&&k| k).count();
        Graph {
            keep,
            exits,
            gap_start,
            gap_to,
            indegree: indeg.into_iter().map(AtomicU32::new).collect(),
            sources,
            kept,
            face_edges,
            boundary_fragments,
        }
    }

    /// Call `f` on each successor of cell `t`.
    #[inline]
    pub fn successors(&self, mesh: &TetMesh, t: u32, mut f: impl FnMut(u32)) {
        let ex = self.exits[t as usize];
        if ex != 0 {
            for face in 0..4 {
                if ex & (1 << face) != 0 {
                    f(mesh.neighbours[t as usize][face]);
                }
            }
        }
        if !self.gap_start.is_empty() {
            let (a, b) = (self.gap_start[t as usize] as usize, self.gap_start[t as usize + 1] as usize);
            for &s in &self.gap_to[a..b] {
                f(s);
            }
        }
    }

    pub fn gap_edge_count(&self) -> usize {
        self.gap_to.len()
    }
}

/// Exact sign of face `f` of cell `t` as seen by the rays (`EXIT_SIGN`: rays
/// leave the cell through it; 0: edge-on).
fn facing(mesh: &TetMesh, view: &View, t: usize, f: usize) -> i32 {
    let tv = &mesh.tets[t];
    let [a, b, c] = FACES[f].map(|k| view.cam[tv[k] as usize]);
    if view.ortho {
        orient2d([a[0], a[1]], [b[0], b[1]], [c[0], c[1]]).1
    } else {
        sign_det3(a, b, c)
    }
}

/// Rows of the rectangle per band of [`gap_edges`].
const BAND_ROWS: u32 = 16;

/// Edges between cells that follow each other along a pixel's ray across
/// empty space, with the in-degrees they add; returns the CSR arrays and the
/// number of boundary crossings.
///
/// The rectangle is cut into bands of rows that are worked on in parallel:
/// each band rasterises the boundary faces that may reach it (only its own
/// rows), buckets its crossings by pixel, orders each pixel's by depth and
/// turns every exit followed by an entry into an edge.  The edges depend on
/// the pixels alone, not on the bands or the order the faces were visited.
fn gap_edges(mesh: &TetMesh, view: &View, keep: &[bool], indeg: &mut [u32]) -> (Vec<u32>, Vec<u32>, usize) {
    let rect = view.rect;
    let rw = rect.width() as usize;
    let bands = rect.height().div_ceil(BAND_ROWS) as usize;
    // the boundary faces that may cover a pixel, with the bands their cell's rows meet
    let faces: Vec<(u32, u8, u32, u32)> = mesh
        .boundary
        .par_iter()
        .filter(|(t, _)| keep[*t as usize])
        .filter_map(|&(t, f)| {
            let bb = CellRaster::bbox_of_cell(view, mesh, t as usize)?;
            Some((t, f, (bb.y0 - rect.y0) / BAND_ROWS, (bb.y1 - 1 - rect.y0) / BAND_ROWS))
        })
        .collect();
    let mut band_start = vec![0usize; bands + 1];
    for &(_, _, b0, b1) in &faces {
        for b in b0..=b1 {
            band_start[b as usize + 1] += 1;
        }
    }
    for b in 0..bands {
        band_start[b + 1] += band_start[b];
    }
    let mut fill = band_start.clone();
    let mut band_faces = vec![0u32; band_start[bands]];
    for (k, &(_, _, b0, b1)) in faces.iter().enumerate() {
        for b in b0..=b1 {
            band_faces[fill[b as usize]] = k as u32;
            fill[b as usize] += 1;
        }
    }
    let per_band: Vec<(Vec<(u32, u32)>, usize)> = (0..bands)
        .into_par_iter()
        .map(|b| {
            let y0 = rect.y0 + b as u32 * BAND_ROWS;
            let y1 = (y0 + BAND_ROWS).min(rect.y1);
            let first = (y0 - rect.y0) as usize * rw;
            let area = (y1 - y0) as usize * rw;
            // (pixel in the band, depth, 0 = exit / 1 = entry, cell)
            let mut frags: Vec<(u32, f64, u8, u32)> = Vec::new();
            for &k in &band_faces[band_start[b]..band_start[b + 1]] {
                let (t, f, _, _) = faces[k as usize];
                let cell = CellRaster::new(view, mesh, t as usize);
                FaceRaster::new(&cell, f as usize).raster(view, (y0, y1), |i, depth, exit| {
                    frags.push(((i - first) as u32, depth, (!exit) as u8, t));
                });
            }
            // bucket by pixel (a counting sort), then order each pixel's
            // crossings by depth, kind and cell: a total order, so the edges
            // do not depend on the order the faces were visited
            let mut start = vec![0u32; area + 1];
            for fr in &frags {
                start[fr.0 as usize + 1] += 1;
            }
            for i in 0..area {
                start[i + 1] += start[i];
            }
            let mut at = start.clone();
            let mut sorted = vec![(0.0f64, 0u8, 0u32); frags.len()];
            for &(px, d, kind, cell) in &frags {
                sorted[at[px as usize] as usize] = (d, kind, cell);
                at[px as usize] += 1;
            }
            let mut out: Vec<(u32, u32)> = Vec::new();
            for px in 0..area {
                let (a, b) = (start[px] as usize, start[px + 1] as usize);
                if b - a < 2 {
                    continue;
                }
                let fr = &mut sorted[a..b];
                fr.sort_unstable_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)).then(x.2.cmp(&y.2)));
                for w in fr.windows(2) {
                    if w[0].1 == 0 && w[1].1 == 1 && w[0].2 != w[1].2 && out.last() != Some(&(w[0].2, w[1].2)) {
                        out.push((w[0].2, w[1].2));
                    }
                }
            }
            (out, frags.len())
        })
        .collect();
    let n_frags = per_band.iter().map(|b| b.1).sum();
    let mut edges: Vec<(u32, u32)> = per_band.into_iter().flat_map(|b| b.0).collect();
    edges.par_sort_unstable();
    edges.dedup();
    let mut start = vec![0u32; mesh.len() + 1];
    for &(a, b) in &edges {
        start[a as usize + 1] += 1;
        indeg[b as usize] += 1;
    }
    for i in 0..mesh.len() {
        start[i + 1] += start[i];
    }
    let to = edges.into_iter().map(|e| e.1).collect();
    (start, to, n_frags)
}

/// Strongly connected components of the subgraph of `nodes` (those for which
/// `alive` holds), by Tarjan's algorithm without recursion.  Returns the
/// components in reverse topological order (a component's successors come
/// before it).
pub(crate) fn components(
    nodes: &[u32],
    alive: impl Fn(u32) -> bool,
    successors: impl Fn(u32, &mut Vec<u32>),
    universe: usize,
) -> Vec<Vec<u32>> {
    const UNSEEN: u32 = u32::MAX;
    struct Search {
        index: Vec<u32>,
        low: Vec<u32>,
        on_stack: Vec<bool>,
        stack: Vec<u32>,
        next: u32,
        // the depth-first search's frames: (node, its live successors, next one)
        frames: Vec<(u32, Vec<u32>, usize)>,
    }
    let mut st = Search {
        index: vec![UNSEEN; universe],
        low: vec![0; universe],
        on_stack: vec![false; universe],
        stack: Vec::new(),
        next: 0,
        frames: Vec::new(),
    };
    let open = |st: &mut Search, v: u32| {
        st.index[v as usize] = st.next;
        st.low[v as usize] = st.next;
        st.next += 1;
        st.stack.push(v);
        st.on_stack[v as usize] = true;
        let mut s = Vec::new();
        successors(v, &mut s);
        s.retain(|&w| alive(w));
        st.frames.push((v, s, 0));
    };
    let mut out = Vec::new();
    for &root in nodes {
        if st.index[root as usize] != UNSEEN || !alive(root) {
            continue;
        }
        open(&mut st, root);
        while let Some(top) = st.frames.last_mut() {
            let v = top.0;
            if top.2 < top.1.len() {
                let w = top.1[top.2];
                top.2 += 1;
                if st.index[w as usize] == UNSEEN {
                    open(&mut st, w);
                } else if st.on_stack[w as usize] {
                    st.low[v as usize] = st.low[v as usize].min(st.index[w as usize]);
                }
                continue;
            }
            st.frames.pop();
            if let Some(parent) = st.frames.last() {
                let p = parent.0 as usize;
                st.low[p] = st.low[p].min(st.low[v as usize]);
            }
            if st.low[v as usize] == st.index[v as usize] {
                let mut comp = Vec::new();
                loop {
                    let w = st.stack.pop().expect("v is on the stack");
                    st.on_stack[w as usize] = false;
                    comp.push(w);
                    if w == v {
                        break;
                    }
                }
                out.push(comp);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn components_find_cycles_and_order() {
        // 0 -> 1 -> 2 -> 0 (a cycle), 2 -> 3, 4 alone, 3 -> 5
        let succ = |v: u32, out: &mut Vec<u32>| match v {
            0 => out.push(1),
            1 => out.push(2),
            2 => out.extend([0, 3]),
            3 => out.push(5),
            _ => {}
        };
        let comps = components(&[0, 1, 2, 3, 4, 5], |_| true, succ, 6);
        let mut big: Vec<Vec<u32>> = comps.iter().filter(|c| c.len() > 1).cloned().collect();
        big[0].sort();
        assert_eq!(big, vec![vec![0, 1, 2]]);
        assert_eq!(comps.len(), 4);
        let pos = |x: u32| comps.iter().position(|c| c.contains(&x)).unwrap();
        assert!(pos(5) < pos(3) && pos(3) < pos(0), "reverse topological: {comps:?}");
        // nodes that are not alive are left out
        let comps = components(&[0, 1, 2], |v| v != 2, succ, 6);
        assert!(comps.iter().all(|c| c.len() == 1));
    }
}

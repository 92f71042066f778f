//! The pre-integrated walk of a ray (DESIGN §6): the lattice segment
//! `[p_k, p_k+1]` belongs to the renderer that owns its front sample `p_k`, and
//! its colour and opacity come from the pre-integrated table at (value at
//! `p_k`, value at `p_k+1`).  The back sample may lie outside the owned region:
//! it is read from the ghost layers (⌈step⌉ + 1 planes, checked), clamped only
//! at the faces of the whole domain, so every brick reads the same value for
//! it as the whole volume does and a split volume composites to the same image.
//!
//! Skipping: a segment whose two ends lie in a transparent macrocell is
//! transparent (its values stay in the cell's range), so after a jump the walk
//! resumes one lattice point *before* the landing point, and the segment that
//! straddles from the transparent cell into the next is taken.  A segment is
//! taken only when the 1D table is not transparent over its value range, so a
//! skipped segment and a taken transparent one add exactly nothing alike.

use crate::grid::volume::Voxel;
use crate::scene::preint::PreTable;

use super::accumulate::Composite;
use super::{Ctx, Loc, March, BATCH};

/// One end of a segment: its value, where it fell, and the field's slope
/// along the ray there (per unit of ray parameter).
#[derive(Clone, Copy)]
struct End {
    v: f32,
    loc: Loc,
    slope: f32,
}

/// A pre-integrated ray between steps: the front sample of its next segment
/// when known, and where the ray leaves the domain.
pub(super) struct PreRay {
    front: Option<End>,
    t_out: f64,
}

#[cfg(target_arch = "x86_64")]
use super::simd::Slopes as Backs;

/// Where this build has no eight-lane walk (never made).
#[cfg(not(target_arch = "x86_64"))]
struct Backs {
    vals: [f32; BATCH],
}

#[cfg(not(target_arch = "x86_64"))]
impl Backs {
    fn end(&self, _: usize) -> End {
        unreachable!("no eight-lane walk on this architecture")
    }
}

#[cfg(target_arch = "x86_64")]
impl Backs {
    /// Lane `i` as a segment's end.
    #[inline(always)]
    fn end(&self, i: usize) -> End {
        End { v: self.vals[i], loc: Loc { l: [0, 1, 2].map(|a| self.l[a][i] as usize), f: [0, 1, 2].map(|a| self.f[a][i]) }, slope: self.slopes[i] }
    }
}

impl<T: Voxel> Ctx<'_, T> {
    /// Point `u` clamped into the stored box (only a back sample beyond the
    /// domain's faces is ever moved by it).
    #[inline(always)]
    fn clamped(&self, mut u: [f64; 3]) -> Loc {
        for (a, x) in u.iter_mut().enumerate() {
            *x = x.max(self.stored_lo[a] as f64).min(self.plane_hi[a] as f64);
        }
        self.locate(u)
    }

    /// Value, location and slope along the ray of lattice point `k`, clamped
    /// into the stored box.
    #[inline(always)]
    fn sample_clamped(&self, m: &March<Composite<'_>>, k: u64) -> End {
        let loc = self.clamped(self.point(&m.r, k));
        let (v, slope) = self.value_slope(loc.l, loc.f, m.r.du);
        End { v, loc, slope }
    }

    /// The point at ray parameter `t` (where the ray crosses the domain's
    /// faces, or between the pieces of a segment), clamped into the stored box.
    #[inline(always)]
    fn at_t(&self, m: &March<Composite<'_>>, t: f64) -> Loc {
        let r = &m.r;
        self.clamped([r.u0[0] + t * r.du[0], r.u0[1] + t * r.du[1], r.u0[2] + t * r.du[2]])
    }

    /// [`Self::sample_clamped`] at ray parameter `t`.
    #[inline(always)]
    fn end_at_t(&self, m: &March<Composite<'_>>, t: f64) -> End {
        let loc = self.at_t(m, t);
        let (v, slope) = self.value_slope(loc.l, loc.f, m.r.du);
        End { v, loc, slope }
    }

    /// Whether a point lies in the whole domain (closed box of voxel centres).
    #[inline(always)]
    fn in_domain(&self, u: [f64; 3]) -> bool {
        (0..3).all(|a| u[a] >= 0.0 && u[a] <= (self.dims[a] - 1) as f64)
    }

    /// Ray parameters where the ray enters and leaves the whole domain (the
    /// same arithmetic in every brick).
    #[inline(always)]
    fn domain_span(&self, m: &March<Composite<'_>>) -> (f64, f64) {
        let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
        for a in 0..3 {
            let (ua, da) = (m.r.u0[a], m.r.du[a]);
            if da != 0.0 {
                let ta = (0.0 - ua) / da;
                let tb = ((self.dims[a] - 1) as f64 - ua) / da;
                t0 = t0.max(ta.min(tb));
                t1 = t1.min(ta.max(tb));
            }
        }
        (t0, t1)
    }

    /// The gradient at a segment's lit sample, [`Self::gradient`]'s bits: with
    /// AVX2 (`V` >= 1) an interior cell takes its eight corner gradients from
    /// twelve loads ([`super::shade8`]), from the bricked copy when the cell
    /// has a cell of its copy's brick on every side (a few cache lines), else
    /// from float32 voxels with x contiguous; other cells the scalar 48.
    #[inline(always)]
    fn lit_gradient<const V: u8>(&self, lit: Loc) -> [f32; 3] {
        let g = self.global(lit.l);
        #[cfg(target_arch = "x86_64")]
        if V >= 1 && (0..3).all(|a| g[a] >= 1 && g[a] <= self.dims[a] - 3) {
            use crate::grid::bricks::{BRICK_CELLS, BRICK_SIDE};
            let (ys, zs) = (BRICK_SIDE as isize, (BRICK_SIDE * BRICK_SIDE) as isize);
            let at = match self.bricked {
                Some(bv) if lit.l.iter().all(|&c| (1..=BRICK_CELLS - 2).contains(&(c & (BRICK_CELLS - 1)))) => {
                    // SAFETY: the cell and its neighbours lie in one brick of the copy
                    Some((unsafe { bv.as_ptr().add(bv.cell_offset(lit.l)) }, ys, zs))
                }
                _ if T::IS_F32 && self.strides[0] == 1 => {
                    // SAFETY: a located cell is stored; float32 voxels
                    Some((unsafe { (self.data.as_ptr() as *const f32).offset(self.local_offset(lit.l)) }, self.strides[1], self.strides[2]))
                }
                _ => None,
            };
            if let Some((p, sy, sz)) = at {
                // SAFETY: V >= 1 only in the AVX2 and AVX-512 tile loops; an
                // interior cell's neighbour planes are stored (the ghost check)
                return unsafe { super::shade8::blend(&super::shade8::corners(p, sy, sz, self.grad_scale), lit.f) };
            }
        }
        self.gradient(g, self.local_offset(lit.l), lit.f)
    }

    /// Add a segment of premultiplied `e` (shaded by the gradient at `lit`)
    /// that covers `len` of a full step (1 for every segment but those cut by
    /// the domain's faces); true when the ray is finished.
    #[inline(always)]
    fn add_segment<const SHADE: bool, const V: u8>(&self, m: &mut March<Composite<'_>>, mut e: [f32; 4], lit: Loc, len: f32) -> bool {
        if len < 1.0 {
            let a = 1.0 - (1.0 - e[3]).powf(len.max(0.0));
            let scale = if e[3] > 0.0 { a / e[3] } else { 0.0 };
            e = [e[0] * scale, e[1] * scale, e[2] * scale, a];
        }
        if e[3] <= 0.0 || e[3].is_nan() {
            return false;
        }
        if SHADE {
            let (sh, light) = m.acc.shading.expect("shaded march has shading");
            if let Some([d, s]) = sh.factors(self.lit_gradient::<V>(lit), light) {
                // light the straight colour e / α: (e/α · d + s).min(1) · α
                let a = e[3];
                for x in e.iter_mut().take(3) {
                    *x = (*x * d + s * a).min(a);
                }
            }
        }
        let acc = &mut m.acc;
        for (c, x) in acc.rgb.iter_mut().zip(e) {
            *c += acc.trans * x;
        }
        acc.trans *= 1.0 - e[3];
        acc.alpha() >= acc.threshold
    }

    /// The segment from value `vf` to `vb`, or None where it adds nothing.
    #[inline(always)]
    fn segment(&self, m: &March<Composite<'_>>, pt: &PreTable, vf: f32, vb: f32) -> Option<[f32; 4]> {
        if vf.is_nan() || vb.is_nan() || m.acc.table.transparent_over(vf.min(vb), vf.max(vb)) {
            None
        } else {
            Some(pt.lookup(vf, vb))
        }
    }

    /// The segment from `front` (value and location) to `back`, starting at
    /// ray parameter `t0` and `len` of a full step long (`span`), lit at
    /// `lit`; true when the ray is finished.  One table look-up where the trilinear field runs close
    /// to the chord between the two values; where it bends away (the
    /// tangents at the ends, [`crate::scene::preint::pieces`]), the segment
    /// is cut into equal pieces with the field sampled between them, each
    /// looked up and corrected to its length, so the image follows the
    /// continuous model instead of the chord.
    #[inline(always)]
    fn take<const SHADE: bool, const V: u8>(&self, m: &mut March<Composite<'_>>, pt: &PreTable, front: &End, back: &End, lit: Loc, span: (f64, f32)) -> bool {
        let (vf, vb) = (front.v, back.v);
        if vf.is_nan() || vb.is_nan() || m.acc.table.transparent_over(vf.min(vb), vf.max(vb)) {
            return false;
        }
        self.take_open::<SHADE, V>(m, pt, front, back, lit, span)
    }

    /// [`Self::take`] of a segment already known to have opacity somewhere
    /// over its value range (neither value NaN).
    #[inline(always)]
    fn take_open<const SHADE: bool, const V: u8>(&self, m: &mut March<Composite<'_>>, pt: &PreTable, front: &End, back: &End, lit: Loc, span: (f64, f32)) -> bool {
        let ((vf, vb), (t0, len)) = ((front.v, back.v), span);
        let h = len * self.dt as f32;
        let rise = vb - vf;
        let n = pt.pieces((front.slope * h - rise).abs().max((back.slope * h - rise).abs()));
        if n == 1 {
            return self.add_segment::<SHADE, V>(m, pt.lookup(vf, vb), lit, len);
        }
        self.take_pieces::<SHADE>(m, pt, (vf, vb), lit, (t0, len), n)
    }

    /// The trilinear value at `l` ([`Self::value_at`]'s bits), from the
    /// bricked copy when there is one: the field between a segment's samples
    /// lies in the cells the walk has just read there.
    #[inline(always)]
    fn field_at(&self, l: Loc) -> f32 {
        match self.bricked {
            Some(bv) => {
                let o = bv.cell_offset(l.l);
                let c: [f32; 8] = std::array::from_fn(|n| bv.corner(o, n & 1, (n >> 1) & 1, n >> 2));
                super::sampling::trilinear(c, l.f)
            }
            None => self.value_at(self.local_offset(l.l), l.f),
        }
    }

    /// [`Self::take`]'s segment from value `vf` to `vb` cut into `n` > 1
    /// pieces.  Out of line (its gradients scalar): few segments bend (7 % of
    /// those with opacity on scene A at azimuth 45, 512²), and the walk's
    /// common case keeps its registers.
    #[cold]
    #[inline(never)]
    fn take_pieces<const SHADE: bool>(&self, m: &mut March<Composite<'_>>, pt: &PreTable, (vf, vb): (f32, f32), lit: Loc, (t0, len): (f64, f32), n: u32) -> bool {
        let (piece, dtp) = (len / n as f32, len as f64 * self.dt / n as f64);
        let (mut va, mut la) = (vf, lit);
        for j in 1..=n {
            // the last piece ends at the back sample; the others at the field between
            let next = if j < n { Some(self.at_t(m, t0 + j as f64 * dtp)) } else { None };
            let vc = match next {
                Some(l) => self.field_at(l),
                None => vb,
            };
            if let Some(e) = self.segment(m, pt, va, vc) {
                if self.add_segment::<SHADE, 0>(m, e, la, piece) {
                    return true;
                }
            }
            if let Some(l) = next {
                (va, la) = (vc, l);
            }
        }
        false
    }

    /// The back samples `k .. k + 8` of a batch (all in the region) eight
    /// lanes at a time, from the bricked copy when there is one (the same
    /// floats as the brick's own voxels), with [`Self::value_slope`]'s bits;
    /// None where this build or brick has no eight-lane path.
    #[inline(always)]
    fn backs8<const V: u8>(&self, m: &March<Composite<'_>>, k: u64) -> Option<Backs> {
        #[cfg(target_arch = "x86_64")]
        if V >= 1 {
            if let Some(b) = &self.batch8 {
                let src = match (b.bricks, self.bricked) {
                    (Some(_), Some(bv)) => bv.as_ptr(),
                    _ => self.data.as_ptr() as *const f32,
                };
                // SAFETY: V is 1 only in the AVX2 tile loop and 2 only in the
                // AVX-512 one; batch8 is set for float32 voxels or a bricked
                // copy (src says which); points k..k+8 lie in the region.
                return Some(unsafe { super::simd::slopes8::<V>(b, src, m.r.u0, m.r.du, k) });
            }
        }
        let _ = (m, k);
        None
    }

    /// Which of the eight segments (`front`, back 0), (back 0, back 1), ...,
    /// (back 6, back 7) have opacity over their value range: bit i where
    /// [`crate::scene::transfer::Table::transparent_over`] is false and neither
    /// value is NaN (the same test, eight lanes at once).
    #[inline(always)]
    fn open8<const V: u8>(&self, m: &March<Composite<'_>>, front: f32, v: &[f32; BATCH]) -> u32 {
        #[cfg(target_arch = "x86_64")]
        if V >= 1 {
            // SAFETY: V >= 1 only in the AVX2 and AVX-512 tile loops.
            return unsafe { super::simd::open8(m.acc.table, front, v) };
        }
        let mut open = 0u32;
        let mut prev = front;
        for (i, &x) in v.iter().enumerate() {
            let t = prev.is_nan() || x.is_nan() || m.acc.table.transparent_over(prev.min(x), prev.max(x));
            open |= (!t as u32) << i;
            prev = x;
        }
        open
    }

    /// March a ray through pre-integrated segments; `m.k ..= m.k1` are the
    /// lattice points in the region (the segments' front samples).  The
    /// domain's faces cut the first and last segments of a ray: the piece
    /// from where the ray enters the domain to its first lattice point is
    /// taken by the renderer owning that point, and the last segment ends
    /// where the ray leaves (their opacity corrected to their length).
    #[inline(always)]
    pub(super) fn march_preint<const SHADE: bool, const SKIP: bool, const V: u8>(&self, m: &mut March<Composite<'_>>, pt: &PreTable) {
        if let Some(mut ray) = self.preint_start::<SHADE, V>(m, pt) {
            self.preint_finish::<SHADE, SKIP, V>(m, pt, &mut ray);
        }
    }

    /// The steps of a started ray to its end.
    #[inline(always)]
    pub(super) fn preint_finish<const SHADE: bool, const SKIP: bool, const V: u8>(&self, m: &mut March<Composite<'_>>, pt: &PreTable, ray: &mut PreRay) {
        while !self.preint_step::<SHADE, SKIP, V>(m, pt, ray) {}
    }

    /// The segment from where the ray enters the domain to its first lattice
    /// point when this renderer owns that point; None when it finished the ray.
    #[inline(always)]
    pub(super) fn preint_start<const SHADE: bool, const V: u8>(&self, m: &mut March<Composite<'_>>, pt: &PreTable) -> Option<PreRay> {
        let k = m.k;
        let (t_in, t_out) = self.domain_span(m);
        let mut ray = PreRay { front: None, t_out };
        if k > 0 && !self.in_domain(self.point(&m.r, k - 1)) {
            let t_k = (k as i64) as f64 * self.dt;
            let len = ((t_k - t_in) * self.inv_dt) as f32;
            if len > 0.0 {
                let b = self.sample_clamped(m, k);
                // lit at its back sample, the first lattice point
                if self.take::<SHADE, V>(m, pt, &self.end_at_t(m, t_in), &b, b.loc, (t_in, len.min(1.0))) {
                    return None;
                }
                ray.front = Some(b);
            }
        }
        Some(ray)
    }

    /// One step of the walk from lattice point `m.k`: a skip over
    /// transparent macrocells or a batch of up to [`BATCH`] segments; true
    /// when the ray is finished.
    #[inline(always)]
    pub(super) fn preint_step<const SHADE: bool, const SKIP: bool, const V: u8>(&self, m: &mut March<Composite<'_>>, pt: &PreTable, ray: &mut PreRay) -> bool {
        let (k, t_out) = (m.k, ray.t_out);
        if k > m.k1 {
            return true;
        }
        if SKIP {
            let l = self.cell_of(self.point(&m.r, k));
            let c = [l[0] >> self.shift, l[1] >> self.shift, l[2] >> self.shift];
            let mi = c[0] + self.mdims[0] * (c[1] + self.mdims[1] * c[2]);
            // SAFETY: stored cells map to macrocells < dims, so mi is in range.
            let lv = unsafe { *self.climb.get_unchecked(mi) };
            if lv > 0 {
                let land = if lv == 1 { self.run_cells(&m.r, c, mi, k) } else { self.jump_from(&m.r, c, lv as u32 - 1, k) };
                // one point early: the segment into the next cell is kept
                let kn = land - 1;
                if kn > k {
                    m.k = kn;
                    ray.front = None;
                    return kn > m.k1;
                }
            }
        }
        // a batch of segments: the back samples first (independent
        // loads the processor overlaps), then the segments in order.  The
        // skipping test runs once per batch: a segment inside a transparent
        // cell is transparent (its values stay in the cell's range), so
        // taking it instead of skipping it adds exactly nothing.
        let k_end = (k + BATCH as u64 - 1).min(m.k1);
        let n = (k_end - k + 1) as usize;
        // every back sample inside the region (so inside the domain, none clamped)
        let inside = k_end < m.k1;
        if let Some(s) = if inside { self.backs8::<V>(m, k + 1) } else { None } {
            let f0 = match ray.front.take() {
                Some(s) => s,
                None => self.sample_clamped(m, k),
            };
            // only the segments with opacity over their value range, found
            // eight at once: the others add exactly nothing (and their ends
            // are never unpacked)
            let mut todo = self.open8::<V>(m, f0.v, &s.vals);
            while todo != 0 {
                let i = todo.trailing_zeros() as usize;
                todo &= todo - 1;
                let f = if i == 0 { f0 } else { s.end(i - 1) };
                let t_k = ((k + i as u64) as i64) as f64 * self.dt;
                if self.take_open::<SHADE, V>(m, pt, &f, &s.end(i), f.loc, (t_k, 1.0)) {
                    m.samples += i as u64 + 1;
                    m.k = k + i as u64;
                    return true;
                }
            }
            m.samples += BATCH as u64;
            ray.front = Some(s.end(BATCH - 1));
            m.k = k_end + 1;
            return m.k > m.k1;
        }
        // the batch at the region's end (or without eight lanes), one sample at a time
        let mut back = [End { v: 0.0, loc: Loc { l: [0; 3], f: [0.0; 3] }, slope: 0.0 }; BATCH];
        for (i, b) in back.iter_mut().enumerate().take(n) {
            *b = self.sample_clamped(m, k + 1 + i as u64);
        }
        for (i, b) in back.iter().enumerate().take(n) {
            let kk = k + i as u64;
            let f = match ray.front.take() {
                Some(s) => s,
                None => self.sample_clamped(m, kk),
            };
            m.samples += 1;
            let t_k = (kk as i64) as f64 * self.dt;
            let done = if inside || self.in_domain(self.point(&m.r, kk + 1)) {
                self.take::<SHADE, V>(m, pt, &f, b, f.loc, (t_k, 1.0))
            } else {
                // the ray leaves the domain inside this segment
                let len = (((t_out - t_k) * self.inv_dt) as f32).clamp(0.0, 1.0);
                self.take::<SHADE, V>(m, pt, &f, &self.end_at_t(m, t_out), f.loc, (t_k, len))
            };
            if done {
                m.k = kk;
                return true;
            }
            ray.front = Some(*b);
        }
        m.k = k_end + 1;
        m.k > m.k1
    }
}

/// The pre-integrated table a render uses (None when not pre-integrating),
/// after checking that the method composites, the table is there and the
/// brick stores the ghost layers pre-integration needs.
pub(super) fn check<'a, T: Voxel>(
    brick: &crate::grid::volume::Brick<'_, T>,
    prepared: &crate::backend::Prepared<'a>,
    params: &crate::backend::RenderParams,
    shade: bool,
) -> crate::Result<Option<&'a PreTable>> {
    use crate::error::invalid;
    if !params.preintegrated {
        return Ok(None);
    }
    if params.method != crate::scene::methods::Method::Composite {
        return invalid(format!("preintegrated needs the composite method, got {}", params.method.info().name));
    }
    let Some(pt) = prepared.preint else {
        return invalid("preintegrated render without a pre-integrated table");
    };
    let layers = crate::scene::preint::ghost_layers(params.step, shade);
    brick.check_layers(layers, &format!("pre-integrated at step {}", params.step))?;
    Ok(Some(pt))
}


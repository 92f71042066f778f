//! Zero-copy views over voxels and bricks of a global grid.
//!
//! Indexing follows DESIGN §2: voxel `(i, j, k)` (x, y, z) sits at
//! `origin + (i, j, k) * spacing`; a box is half-open per axis in (x, y, z) order.
//! The voxels live in the caller's memory (a numpy array, maybe memory-mapped)
//! and are addressed through element strides, so C-ordered, Fortran-ordered and
//! sliced arrays are all read in place.

use std::marker::PhantomData;

use crate::error::{Error, Result};
use crate::geom::Vec3;

/// A voxel type the renderer samples natively.
pub trait Voxel: Copy + Send + Sync + 'static {
    const NAME: &'static str;
    /// The type is `f32` (its voxels can be loaded as they are stored).
    const IS_F32: bool = false;
    fn to_f32(self) -> f32;
}

macro_rules! voxel {
    ($t:ty) => {
        impl Voxel for $t {
            const NAME: &'static str = stringify!($t);
            #[inline(always)]
            fn to_f32(self) -> f32 {
                self as f32
            }
        }
    };
}
voxel!(u8);
voxel!(u16);
voxel!(i16);
impl Voxel for f32 {
    const NAME: &'static str = "f32";
    const IS_F32: bool = true;
    #[inline(always)]
    fn to_f32(self) -> f32 {
        self
    }
}

/// Half-open voxel index box, per axis in (x, y, z) order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IndexBox {
    pub lo: [usize; 3],
    pub hi: [usize; 3],
}

impl IndexBox {
    /// The stored box of an owned box: grown by the ghost layers (see
    /// [`ghost_layers`]), clipped to the domain of `dims` planes.
    pub fn grown(&self, dims: [usize; 3], shading: bool) -> IndexBox {
        let (glo, ghi) = ghost_layers(shading);
        let mut b = *self;
        for a in 0..3 {
            b.lo[a] = self.lo[a].saturating_sub(glo);
            b.hi[a] = (self.hi[a] + ghi).min(dims[a]);
        }
        b
    }

    pub fn new(lo: [usize; 3], hi: [usize; 3]) -> Self {
        Self { lo, hi }
    }
    pub fn of_dims(dims: [usize; 3]) -> Self {
        Self { lo: [0; 3], hi: dims }
    }
    pub fn size(&self) -> [usize; 3] {
        [self.hi[0] - self.lo[0], self.hi[1] - self.lo[1], self.hi[2] - self.lo[2]]
    }
    pub fn contains(&self, other: &IndexBox) -> bool {
        (0..3).all(|a| self.lo[a] <= other.lo[a] && other.hi[a] <= self.hi[a])
    }
    pub fn is_empty(&self) -> bool {
        (0..3).any(|a| self.hi[a] <= self.lo[a])
    }
}

/// The global regular grid: sizes, spacing and origin of the whole domain.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    pub dims: [usize; 3],
    pub spacing: [f64; 3],
    pub origin: [f64; 3],
}

impl Grid {
    pub fn validate(&self) -> Result<()> {
        for a in 0..3 {
            if self.dims[a] < 2 {
                return Err(Error::Shape(format!(
                    "every axis needs at least 2 voxels, got dims {:?}",
                    self.dims
                )));
            }
            if !(self.spacing[a] > 0.0 && self.spacing[a].is_finite()) {
                return Err(Error::InvalidArgument(format!(
                    "spacing must be positive and finite, got {:?}",
                    self.spacing
                )));
            }
            if !self.origin[a].is_finite() {
                return Err(Error::InvalidArgument(format!(
                    "origin must be finite, got {:?}",
                    self.origin
                )));
            }
        }
        Ok(())
    }

    /// World coordinate of voxel plane `i` along `axis`: `origin + i * spacing`,
    /// computed the same way everywhere so that brick faces agree bit for bit.
    #[inline]
    pub fn plane(&self, axis: usize, i: usize) -> f64 {
        self.origin[axis] + i as f64 * self.spacing[axis]
    }

    pub fn min_spacing(&self) -> f64 {
        self.spacing[0].min(self.spacing[1]).min(self.spacing[2])
    }

    /// World box of the whole domain: first to last voxel centre.
    pub fn bounds(&self) -> (Vec3, Vec3) {
        let lo = Vec3::new(self.origin[0], self.origin[1], self.origin[2]);
        let hi = Vec3::new(
            self.plane(0, self.dims[0] - 1),
            self.plane(1, self.dims[1] - 1),
            self.plane(2, self.dims[2] - 1),
        );
        (lo, hi)
    }
}

/// A read-only strided 3D view; `at(i, j, k)` is voxel x = i, y = j, z = k.
#[derive(Clone, Copy)]
pub struct StridedView<'a, T> {
    ptr: *const T,
    shape: [usize; 3],
    strides: [isize; 3],
    _life: PhantomData<&'a T>,
}

// SAFETY: the view is read-only; the data it points to outlives 'a and is not
// written while the view exists (the binding holds a read borrow of the array).
unsafe impl<T: Sync> Send for StridedView<'_, T> {}
unsafe impl<T: Sync> Sync for StridedView<'_, T> {}

impl<'a, T: Voxel> StridedView<'a, T> {
    /// A view over a C-ordered `[z][y][x]` slice of `shape = (nx, ny, nz)` voxels.
    pub fn from_slice(data: &'a [T], shape: [usize; 3]) -> Result<Self> {
        let n = shape[0] * shape[1] * shape[2];
        if data.len() != n {
            return Err(Error::Shape(format!(
                "slice of {} voxels does not match dims {:?}",
                data.len(),
                shape
            )));
        }
        Ok(Self {
            ptr: data.as_ptr(),
            shape,
            strides: [1, shape[0] as isize, (shape[0] * shape[1]) as isize],
            _life: PhantomData,
        })
    }

    /// # Safety
    /// `ptr` offset by any in-range index combination of `shape` and `strides`
    /// (in elements) must point at a valid `T` that stays valid and unmodified for 'a.
    pub unsafe fn from_raw(ptr: *const T, shape: [usize; 3], strides: [isize; 3]) -> Self {
        Self { ptr, shape, strides, _life: PhantomData }
    }

    pub fn shape(&self) -> [usize; 3] {
        self.shape
    }

    /// The sub-view of `shape` voxels starting at voxel `lo` (no copy).
    pub fn sub(&self, lo: [usize; 3], shape: [usize; 3]) -> Result<Self> {
        for a in 0..3 {
            if lo[a] + shape[a] > self.shape[a] || shape[a] == 0 {
                return Err(Error::Shape(format!(
                    "sub-view at {lo:?} of {shape:?} voxels does not fit in {:?}",
                    self.shape
                )));
            }
        }
        let off = self.offset(lo[0], lo[1], lo[2]);
        // SAFETY: the sub-box lies inside this view, checked above.
        Ok(Self { ptr: unsafe { self.ptr.offset(off) }, shape, strides: self.strides, _life: PhantomData })
    }
    pub fn strides(&self) -> [isize; 3] {
        self.strides
    }

    /// The voxel at index (0, 0, 0).
    pub fn as_ptr(&self) -> *const T {
        self.ptr
    }

    /// Element offset of voxel `(i, j, k)`.
    #[inline(always)]
    pub fn offset(&self, i: usize, j: usize, k: usize) -> isize {
        i as isize * self.strides[0] + j as isize * self.strides[1] + k as isize * self.strides[2]
    }

    /// # Safety
    /// `off` must be an offset returned by [`Self::offset`] for in-range indices,
    /// possibly plus in-range strides.
    #[inline(always)]
    pub unsafe fn at_offset(&self, off: isize) -> f32 {
        (*self.ptr.offset(off)).to_f32()
    }

    /// # Safety
    /// As [`Self::at_offset`]; the voxel itself, not converted.
    #[inline(always)]
    pub unsafe fn raw(&self, off: isize) -> T {
        *self.ptr.offset(off)
    }

    #[inline]
    pub fn at(&self, i: usize, j: usize, k: usize) -> f32 {
        assert!(i < self.shape[0] && j < self.shape[1] && k < self.shape[2]);
        // SAFETY: indices checked just above.
        unsafe { self.at_offset(self.offset(i, j, k)) }
    }

    /// Visit every voxel in x-fastest order of `k`, `j` rows (used by statistics).
    pub fn for_each_row(&self, k: usize, j: usize, mut f: impl FnMut(f32)) {
        let base = self.offset(0, j, k);
        for i in 0..self.shape[0] {
            // SAFETY: i < nx, j and k are the caller's in-range rows.
            f(unsafe { self.at_offset(base + i as isize * self.strides[0]) });
        }
    }
}

/// What one renderer renders: the voxels it stores (`stored`, a box of the global
/// grid whose data `data` holds) and the box of voxel planes it owns.
///
/// Ownership by position (DESIGN §2): a brick owning planes `i0 .. i1-1` owns the
/// coordinates `[x(i0), x(i1))` along that axis; faces on the domain's outer
/// boundary are closed, so the last brick owns `[x(i0), x(n-1)]`.
#[derive(Clone, Copy)]
pub struct Brick<'a, T> {
    pub data: StridedView<'a, T>,
    pub grid: Grid,
    pub stored: IndexBox,
    pub owned: IndexBox,
}

/// Ghost planes needed beyond an owned box: (low side, high side).
pub fn ghost_layers(shading: bool) -> (usize, usize) {
    if shading {
        (1, 2)
    } else {
        (0, 1)
    }
}

impl<'a, T: Voxel> Brick<'a, T> {
    /// The whole volume as one brick.
    pub fn whole(data: StridedView<'a, T>, spacing: [f64; 3], origin: [f64; 3]) -> Result<Self> {
        let dims = data.shape();
        let grid = Grid { dims, spacing, origin };
        grid.validate()?;
        Ok(Self { data, grid, stored: IndexBox::of_dims(dims), owned: IndexBox::of_dims(dims) })
    }

    pub fn new(data: StridedView<'a, T>, grid: Grid, stored_lo: [usize; 3], owned: IndexBox) -> Result<Self> {
        grid.validate()?;
        let s = data.shape();
        let stored = IndexBox::new(stored_lo, [stored_lo[0] + s[0], stored_lo[1] + s[1], stored_lo[2] + s[2]]);
        if !IndexBox::of_dims(grid.dims).contains(&stored) {
            return Err(Error::Shape(format!(
                "stored box {:?}..{:?} lies outside the domain dims {:?}",
                stored.lo, stored.hi, grid.dims
            )));
        }
        if owned.is_empty() || !stored.contains(&owned) {
            return Err(Error::Shape(format!(
                "owned box {:?}..{:?} is empty or not inside the stored box {:?}..{:?}",
                owned.lo, owned.hi, stored.lo, stored.hi
            )));
        }
        for a in 0..3 {
            if s[a] < 2 {
                return Err(Error::Shape(format!("stored box needs at least 2 planes per axis, got {s:?}")));
            }
        }
        Ok(Self { data, grid, stored, owned })
    }

    /// Check that the stored box carries the ghost planes sampling needs.
    pub fn check_ghosts(&self, shading: bool) -> Result<()> {
        self.check_layers(ghost_layers(shading), &format!("with shading={shading}"))
    }

    /// Check that the stored box carries `(low, high)` ghost planes beyond the
    /// owned box (clipped to the domain); `why` ends the error's sentence.
    pub fn check_layers(&self, (glo, ghi): (usize, usize), why: &str) -> Result<()> {
        for a in 0..3 {
            let need_lo = self.owned.lo[a].saturating_sub(glo);
            let need_hi = (self.owned.hi[a] + ghi).min(self.grid.dims[a]);
            if self.stored.lo[a] > need_lo || self.stored.hi[a] < need_hi {
                return Err(Error::Shape(format!(
                    "brick along {} stores planes {}..{} but owning {}..{} {} needs {}..{}",
                    ["x", "y", "z"][a],
                    self.stored.lo[a],
                    self.stored.hi[a],
                    self.owned.lo[a],
                    self.owned.hi[a],
                    why,
                    need_lo,
                    need_hi
                )));
            }
        }
        Ok(())
    }
}

/// An axis-aligned world box with per-axis closedness of its high face; a point
/// is inside when `lo <= p` and `p < hi` (or `p <= hi` where `hi_closed`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Region {
    pub lo: [f64; 3],
    pub hi: [f64; 3],
    pub hi_closed: [bool; 3],
}

impl Region {
    /// The world region owned by `owned` planes of `grid`.
    pub fn owned(grid: &Grid, owned: &IndexBox) -> Self {
        let mut r = Region { lo: [0.0; 3], hi: [0.0; 3], hi_closed: [false; 3] };
        for a in 0..3 {
            r.lo[a] = grid.plane(a, owned.lo[a]);
            if owned.hi[a] >= grid.dims[a] {
                r.hi[a] = grid.plane(a, grid.dims[a] - 1);
                r.hi_closed[a] = true;
            } else {
                r.hi[a] = grid.plane(a, owned.hi[a]);
            }
        }
        r
    }

    /// The same region in continuous voxel coordinates of the domain, where
    /// plane `i` sits at `i` exactly: the form the ray caster tests points in.
    pub fn owned_voxels(grid: &Grid, owned: &IndexBox) -> Self {
        let mut r = Region { lo: [0.0; 3], hi: [0.0; 3], hi_closed: [false; 3] };
        for a in 0..3 {
            r.lo[a] = owned.lo[a] as f64;
            if owned.hi[a] >= grid.dims[a] {
                r.hi[a] = (grid.dims[a] - 1) as f64;
                r.hi_closed[a] = true;
            } else {
                r.hi[a] = owned.hi[a] as f64;
            }
        }
        r
    }

    /// Intersect with a closed crop box `[lo, hi]`.
    pub fn crop(&self, lo: [f64; 3], hi: [f64; 3]) -> Self {
        let mut r = *self;
        for a in 0..3 {
            r.lo[a] = r.lo[a].max(lo[a]);
            if hi[a] < r.hi[a] {
                r.hi[a] = hi[a];
                r.hi_closed[a] = true;
            }
        }
        r
    }

    #[inline(always)]
    pub fn contains_axis(&self, a: usize, v: f64) -> bool {
        v >= self.lo[a] && (v < self.hi[a] || (self.hi_closed[a] && v <= self.hi[a]))
    }

    #[inline(always)]
    pub fn contains(&self, p: Vec3) -> bool {
        self.contains_axis(0, p.x) && self.contains_axis(1, p.y) && self.contains_axis(2, p.z)
    }

    pub fn is_empty(&self) -> bool {
        (0..3).any(|a| self.hi[a] < self.lo[a] || (self.hi[a] == self.lo[a] && !self.hi_closed[a]))
    }

    pub fn corners(&self) -> [Vec3; 8] {
        let mut out = [Vec3::default(); 8];
        for (n, c) in out.iter_mut().enumerate() {
            *c = Vec3::new(
                if n & 1 == 0 { self.lo[0] } else { self.hi[0] },
                if n & 2 == 0 { self.lo[1] } else { self.hi[1] },
                if n & 4 == 0 { self.lo[2] } else { self.hi[2] },
            );
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> Grid {
        Grid { dims: [5, 4, 3], spacing: [0.5, 1.0, 2.0], origin: [1.0, 0.0, -1.0] }
    }

    #[test]
    fn neighbouring_bricks_share_no_point() {
        let g = grid();
        let a = Region::owned(&g, &IndexBox::new([0, 0, 0], [2, 4, 3]));
        let b = Region::owned(&g, &IndexBox::new([2, 0, 0], [5, 4, 3]));
        let face = g.plane(0, 2);
        assert!(!a.contains_axis(0, face) && b.contains_axis(0, face));
        let far = g.plane(0, 4);
        assert!(b.contains_axis(0, far), "the domain's far face is kept");
        assert!(!b.contains_axis(0, far + 1e-12));
    }

    #[test]
    fn strided_view_reads_x_fastest() {
        let data: Vec<u16> = (0..60).collect();
        let v = StridedView::from_slice(&data, [5, 4, 3]).unwrap();
        assert_eq!(v.at(1, 0, 0), 1.0);
        assert_eq!(v.at(0, 1, 0), 5.0);
        assert_eq!(v.at(0, 0, 1), 20.0);
    }

    #[test]
    fn ghost_checks_name_the_axis() {
        let data = vec![0u8; 3 * 4 * 3];
        let v = StridedView::from_slice(&data, [3, 4, 3]).unwrap();
        let b = Brick::new(v, grid(), [0, 0, 0], IndexBox::new([0, 0, 0], [3, 4, 3])).unwrap();
        let err = b.check_ghosts(false).unwrap_err().to_string();
        assert!(err.contains("along x"), "{err}");
    }
}

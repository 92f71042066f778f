"""An independent numpy reference renderer, written from ``docs/conventions.md``.

It exists to check diaphane's ray caster, so it is written from the specification
only (``docs/conventions.md`` and ``shared/DESIGN.md`` §2), never from the renderer's
sources. Clarity beats speed: it is meant for small volumes (up to ~16³ voxels) and
small images (~32×24 pixels). Everything is computed in float64.

What it implements, in the order of the specification:

* **Camera and rays.** ``forward = normalize(focal - position)``,
  ``right = normalize(forward × view_up)``, ``up = right × forward``; pixel
  ``(px, py)`` maps to ``sx = ((px + 0.5) / W) * 2 - 1``, ``sy = 1 - ((py + 0.5) / H) * 2``
  (row 0 at the top). Perspective: ``half_h = tan(fov / 2)``, ``half_w = half_h * W / H``,
  rays start at the eye with direction
  ``normalize(forward + right * (sx * half_w) + up * (sy * half_h))``. Orthographic:
  ``half_h = view_height / 2``, rays start at
  ``position + right * (sx * half_w) + up * (sy * half_h)`` with direction ``forward``.
* **The global lattice.** ``dt = step * min(spacing)``, samples at ``t_k = k * dt`` for
  ``k = 0, 1, 2, ...`` at ``p = start + (k * dt) * dir`` (per component, float64).
  Nothing before the ray start (``k < 0``) is ever sampled.
* **Ownership.** The whole volume owns the closed box ``[x(0), x(n-1)]`` on every axis,
  ``x(i) = origin + i * spacing``; a sample is taken iff its point lies inside it on all
  three axes.
* **Clip planes** (DESIGN §6). A sample is taken only if, besides, it lies on the
  non-negative side of every clip plane ``(q, n)``: ``n · (p - q) >= 0``.
* **Reconstruction.** ``u = (p - origin) / spacing``, cell ``c = clamp(floor(u), 0, n-2)``,
  fraction ``f = clamp(u - c, 0, 1)``, trilinear interpolation x first, then y, then z,
  with ``lerp(a, b, f) = a * (1 - f) + b * f``. A sample with any NaN corner is skipped
  (it contributes nothing and is not a hit).
* **Transfer function.** Piecewise-linear colour and opacity points, constant beyond the
  ends; a 1024-entry table over ``[vmin, vmax]`` whose entry ``j`` is evaluated at
  ``vmin + j * (vmax - vmin) / 1023``, with the opacity corrected for the step:
  ``a = 1 - (1 - a_tf) ** step``. Lookup: ``x = clamp((v - vmin) * 1023 / (vmax - vmin),
  0, 1023)``, ``i = min(floor(x), 1022)``, ``f = x - i``, ``T[i] * (1 - f) + T[i+1] * f``.
* **Methods.** ``composite``: front to back, for each sample with ``a > 0``: optional
  shading, ``w = (1 - A) * a``, ``C += w * c``, ``A += w``; with early termination at
  ``T`` the ray stops after the first sample that makes ``A >= T``; output premultiplied
  ``(C, A)``. ``mip`` / ``minip`` / ``average``: max / min / mean of the sample values,
  mapped through the table's colour, opacity 1; no sample → transparent, scalar NaN.
* **Shading.** Voxel gradients by central differences ``(v[i+1] - v[i-1]) / (2 * spacing)``,
  one-sided at the domain's faces; the gradient at a sample is the trilinear
  interpolation (same cell and fractions) of the 8 corner gradients. Headlight
  ``L = -dir``, ``n = g / |g|``, ``d = min(|n · L|, 1)``,
  ``c' = min(c * (ka + kd * d) + ks * d ** shininess, 1)``; a zero gradient leaves ``c``
  unshaded. Beyond the spec, which is silent on it: a NaN gradient (a NaN voxel in the
  stencil of a sample whose 8 corners are finite) also leaves ``c`` unshaded, as
  diaphane does.

Besides the image, :func:`render` returns diagnostics that say where the comparison is
ill-conditioned (a sample point within a hair of the domain's faces, an early
termination decided by a hair, a sample gradient close to zero), so that the tests can
prove their scenes are well-conditioned instead of silently loosening the tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

TABLE_SIZE = 1024


# --------------------------------------------------------------------------- inputs


@dataclass
class RefCamera:
    position: Sequence[float]
    focal_point: Sequence[float]
    view_up: Sequence[float]
    fov: float = 30.0
    projection: str = "perspective"
    view_height: float | None = None


@dataclass
class RefTransferFunction:
    colors: Sequence[Sequence[float]]      # (v, r, g, b)
    opacities: Sequence[Sequence[float]]   # (v, a)
    domain: Sequence[float]                # (vmin, vmax)


@dataclass
class RefShading:
    ambient: float = 0.2
    diffuse: float = 0.7
    specular: float = 0.3
    shininess: float = 20.0


@dataclass
class RefResult:
    rgba: np.ndarray                 # H×W×4 float64, premultiplied
    scalar: np.ndarray | None        # H×W float64 (NaN: no sample) or None for composite
    hits: np.ndarray                 # H×W int: number of samples taken (non-NaN)
    #: number of lattice points within ``boundary_eps`` (in voxels) of a face of the
    #: domain, where the in/out decision could flip with the last bit of the point
    boundary_samples: int = 0
    #: pixels whose early-termination decision is within ``threshold_eps`` of ``T``
    et_ambiguous: np.ndarray | None = None
    #: smallest |gradient| / (value range / min spacing) over shaded, visible samples
    min_rel_gradient: float = np.inf
    extra: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- camera


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def lowbias32(x: np.ndarray) -> np.ndarray:
    """The integer hash of the jitter (DESIGN §6), in uint32 wrapping arithmetic."""
    x = np.asarray(x, np.uint32).copy()
    x ^= x >> np.uint32(16)
    x *= np.uint32(0x7FEB352D)
    x ^= x >> np.uint32(15)
    x *= np.uint32(0x846CA68B)
    x ^= x >> np.uint32(16)
    return x


def jitter_offsets(width: int, height: int) -> np.ndarray:
    """j(px, py) = lowbias32(py * 65536 + px) / 2^32 per pixel, H×W (row = py)."""
    py, px = np.mgrid[0:height, 0:width].astype(np.uint32)
    return lowbias32(py * np.uint32(65536) + px).astype(np.float64) / 2.0 ** 32


def camera_rays(cam: RefCamera, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Ray starts and directions, each H×W×3 float64 (row 0 at the top)."""
    position = np.asarray(cam.position, np.float64)
    focal = np.asarray(cam.focal_point, np.float64)
    view_up = np.asarray(cam.view_up, np.float64)
    forward = _normalize(focal - position)
    right = _normalize(np.cross(forward, view_up))
    up = np.cross(right, forward)

    px = np.arange(width, dtype=np.float64)
    py = np.arange(height, dtype=np.float64)
    sx = ((px + 0.5) / width) * 2 - 1          # shape (W,)
    sy = 1 - ((py + 0.5) / height) * 2         # shape (H,)
    sx = sx[None, :, None]                     # (1, W, 1)
    sy = sy[:, None, None]                     # (H, 1, 1)

    if cam.projection == "perspective":
        half_h = np.tan(np.radians(cam.fov) / 2)
        half_w = half_h * width / height
        direction = _normalize(forward + right * (sx * half_w) + up * (sy * half_h))
        start = np.broadcast_to(position, direction.shape).copy()
    elif cam.projection == "orthographic":
        half_h = cam.view_height / 2
        half_w = half_h * width / height
        start = position + right * (sx * half_w) + up * (sy * half_h)
        direction = np.broadcast_to(forward, start.shape).copy()
    else:
        raise ValueError(f"unknown projection {cam.projection!r}")
    return start, direction


# --------------------------------------------------------------------------- transfer function


def bake_table(tf: RefTransferFunction, step: float) -> np.ndarray:
    """The 1024×4 table (r, g, b straight; opacity corrected for ``step``)."""
    vmin, vmax = float(tf.domain[0]), float(tf.domain[1])
    j = np.arange(TABLE_SIZE, dtype=np.float64)
    v = vmin + j * (vmax - vmin) / (TABLE_SIZE - 1)
    colors = np.asarray(tf.colors, np.float64)
    opac = np.asarray(tf.opacities, np.float64)
    # np.interp: piecewise linear between the points, constant beyond the first and last
    table = np.empty((TABLE_SIZE, 4))
    for ch in range(3):
        table[:, ch] = np.interp(v, colors[:, 0], colors[:, 1 + ch])
    a_tf = np.interp(v, opac[:, 0], opac[:, 1])
    table[:, 3] = 1 - (1 - a_tf) ** step
    return table


def lookup(table: np.ndarray, domain: Sequence[float], v: np.ndarray) -> np.ndarray:
    """Linearly interpolated table lookup of values ``v`` → (..., 4)."""
    vmin, vmax = float(domain[0]), float(domain[1])
    v = np.asarray(v, np.float64)
    x = np.clip((v - vmin) * (TABLE_SIZE - 1) / (vmax - vmin), 0, TABLE_SIZE - 1)
    i = np.minimum(np.floor(x), TABLE_SIZE - 2).astype(np.int64)
    f = (x - i)[..., None]
    return table[i] * (1 - f) + table[i + 1] * f


# --------------------------------------------------------------------------- volume


def _lerp(a, b, f):
    return a * (1 - f) + b * f


def voxel_gradients(data_xyz: np.ndarray, spacing: Sequence[float]) -> np.ndarray:
    """Gradient at every voxel, shape (nx, ny, nz, 3): central differences inside,
    one-sided differences at the domain's faces."""
    g = np.empty(data_xyz.shape + (3,))
    for axis in range(3):
        v = np.moveaxis(data_xyz, axis, 0)
        h = float(spacing[axis])
        d = np.empty_like(v)
        d[1:-1] = (v[2:] - v[:-2]) / (2 * h)
        d[0] = (v[1] - v[0]) / h
        d[-1] = (v[-1] - v[-2]) / h
        g[..., axis] = np.moveaxis(d, 0, axis)
    return g


def _cells_and_fractions(u: np.ndarray, dims: np.ndarray):
    """Clamped cell index and fraction per axis for continuous voxel coordinates u (N×3)."""
    c = np.clip(np.floor(u), 0, dims - 2).astype(np.int64)
    f = np.clip(u - c, 0.0, 1.0)
    return c, f


def _trilinear(field_xyz: np.ndarray, c: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Trilinear interpolation, x first, then y, then z. ``field_xyz`` is indexed
    [x, y, z] (optionally with trailing components); c, f are N×3."""
    i, j, k = c[:, 0], c[:, 1], c[:, 2]
    fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
    extra = field_xyz.ndim - 3
    if extra:
        fx, fy, fz = (a.reshape(a.shape + (1,) * extra) for a in (fx, fy, fz))

    def v(di, dj, dk):
        return field_xyz[i + di, j + dj, k + dk]

    c00 = _lerp(v(0, 0, 0), v(1, 0, 0), fx)
    c10 = _lerp(v(0, 1, 0), v(1, 1, 0), fx)
    c01 = _lerp(v(0, 0, 1), v(1, 0, 1), fx)
    c11 = _lerp(v(0, 1, 1), v(1, 1, 1), fx)
    c0 = _lerp(c00, c10, fy)
    c1 = _lerp(c01, c11, fy)
    return _lerp(c0, c1, fz)


def _any_nan_corner(data_xyz: np.ndarray, c: np.ndarray) -> np.ndarray:
    i, j, k = c[:, 0], c[:, 1], c[:, 2]
    bad = np.zeros(len(c), bool)
    for di in (0, 1):
        for dj in (0, 1):
            for dk in (0, 1):
                bad |= np.isnan(data_xyz[i + di, j + dj, k + dk])
    return bad


# --------------------------------------------------------------------------- shading


def shade(color: np.ndarray, grad: np.ndarray, direction: np.ndarray, s: RefShading) -> np.ndarray:
    """Blinn–Phong headlight shading of straight colours (N×3) with gradients (N×3)
    along ray directions (N×3)."""
    L = -direction
    norm = np.linalg.norm(grad, axis=-1, keepdims=True)[:, 0]
    # A zero gradient leaves c unshaded (spec). NOT IN THE SPEC: a NaN gradient (a NaN
    # voxel in the gradient stencil of a sample whose 8 value corners are all finite)
    # is treated the same way; this is what diaphane does (found by rendering, see
    # test_nan_voxels_shaded), and the spec should say so.
    unshaded = (norm == 0) | ~np.isfinite(norm)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = grad / norm[:, None]
    d = np.minimum(np.abs(np.sum(n * L, axis=-1)), 1.0)[:, None]
    with np.errstate(invalid="ignore"):
        shaded = np.minimum(color * (s.ambient + s.diffuse * d) + s.specular * d ** s.shininess, 1.0)
    return np.where(unshaded[:, None], color, shaded)


def owned(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The ownership rule for the whole volume: the closed box [x(0), x(n-1)] on every
    axis. ``p`` is (..., 3); returns (...) bool."""
    return np.all((p >= lo) & (p <= hi), axis=-1)


def composite_front_to_back(rgba_samples: np.ndarray, early_termination: float | None,
                            threshold_eps: float = 1e-5) -> tuple[np.ndarray, np.ndarray]:
    """Front-to-back compositing of per-ray samples (R×K×4: straight colour, corrected
    opacity; zeros where no sample) → premultiplied R×4, and the rays whose
    early-termination decision was taken within ``threshold_eps`` of the threshold."""
    nrays, K = rgba_samples.shape[:2]
    C = np.zeros((nrays, 3))
    A = np.zeros(nrays)
    active = np.ones(nrays, bool)
    ambiguous = np.zeros(nrays, bool)
    for k in range(K):
        col = rgba_samples[:, k, :3]
        a = rgba_samples[:, k, 3]
        use = active & (a > 0)
        w = np.where(use, (1 - A) * a, 0.0)
        C += w[:, None] * col
        A += w
        if early_termination is not None:
            # stop after the first sample that makes A >= T
            ambiguous |= use & (np.abs(A - early_termination) < threshold_eps)
            active &= ~(use & (A >= early_termination))
    return np.concatenate([C, A[:, None]], axis=1), ambiguous


# --------------------------------------------------------------------------- render


def render(
    array_zyx: np.ndarray,
    spacing: Sequence[float],
    origin: Sequence[float],
    camera: RefCamera,
    tf: RefTransferFunction,
    width: int,
    height: int,
    step: float = 0.5,
    method: str = "composite",
    shading: bool | RefShading = False,
    early_termination: float | None = None,
    *,
    boundary_eps: float = 1e-9,
    threshold_eps: float = 1e-5,
    clip_planes: Sequence = (),
    jitter: bool = False,
) -> RefResult:
    """Render ``array_zyx`` (indexed [z, y, x]) exactly as the conventions say.

    ``boundary_eps`` (in voxels) and ``threshold_eps`` (in opacity) only size the
    diagnostics; they never change the image.
    """
    data = np.asarray(array_zyx).astype(np.float64).transpose(2, 1, 0)   # [x, y, z]
    dims = np.array(data.shape)                                         # (nx, ny, nz)
    spacing = np.asarray(spacing, np.float64)
    origin = np.asarray(origin, np.float64)
    if shading is True:
        shading = RefShading()
    if method not in METHODS:
        raise ValueError(f"the reference does not know method {method!r}")

    # --- rays
    start, direction = camera_rays(camera, width, height)
    if jitter:
        # the lattice of pixel (px, py) moves forward by j(px, py) dt (DESIGN §6)
        j = jitter_offsets(width, height)
        start = start + direction * (j * (step * np.asarray(spacing, np.float64).min()))[..., None]
    start = start.reshape(-1, 3)
    direction = direction.reshape(-1, 3)
    nrays = len(start)

    # --- the lattice: dt = step * min(spacing); t_k = k * dt; p = start + t_k * dir.
    # Every k from 0 up to a conservative K is visited (no slab test): no point of the
    # domain is farther from a ray start than the farthest domain corner.
    dt = step * spacing.min()
    lo = origin
    hi = origin + (dims - 1) * spacing
    corners = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])])
    t_far = np.linalg.norm(start[:, None, :] - corners[None], axis=-1).max()
    K = int(np.ceil(t_far / dt)) + 2
    t = np.arange(K) * dt                                              # t_k = k * dt, (K,)
    p = start[:, None, :] + t[None, :, None] * direction[:, None, :]   # (R, K, 3)

    # --- ownership: a sample is taken iff p lies in the closed box [x(0), x(n-1)]^3
    inside = owned(p, lo, hi)                                          # (R, K)
    for q, n in clip_planes:                                           # kept: n · (p - q) >= 0
        inside &= np.einsum("rki,i->rk", p - np.asarray(q, np.float64), np.asarray(n, np.float64)) >= 0

    # diagnostics: lattice points within a hair of a face, where the last bit decides
    u_all = (p - origin) / spacing
    near_face = np.any((np.abs(u_all) < boundary_eps) | (np.abs(u_all - (dims - 1)) < boundary_eps), axis=-1)
    roughly_inside = np.all((u_all > -boundary_eps) & (u_all < dims - 1 + boundary_eps), axis=-1)
    boundary_samples = int(np.count_nonzero(near_face & roughly_inside))

    # --- reconstruction at the owned points: u = (p - origin) / spacing, clamped cell
    # and fraction, trilinear; a sample with a NaN corner is skipped (not a hit)
    ridx, kidx = np.nonzero(inside)
    u = (p[ridx, kidx] - origin) / spacing
    c, f = _cells_and_fractions(u, dims)
    taken = ~_any_nan_corner(data, c)
    ridx, kidx, c, f = ridx[taken], kidx[taken], c[taken], f[taken]
    value = _trilinear(data, c, f)

    sampled = np.zeros((nrays, K), bool)       # (ray, k): a sample was taken
    sampled[ridx, kidx] = True
    values = np.zeros((nrays, K))
    values[ridx, kidx] = value
    hits = sampled.sum(axis=1)

    table = bake_table(tf, step)
    extra: dict = {"dt": dt, "K": K}

    if method == "composite":
        # per-sample (r, g, b, a): table colour (straight) and corrected opacity
        rgba_s = np.zeros((nrays, K, 4))
        rgba_s[ridx, kidx] = lookup(table, tf.domain, value)
        min_rel_grad = np.inf
        if shading:
            # gradient at the sample: trilinear (same cell, same fractions) of the
            # voxel gradients at the 8 corners; only samples with a > 0 are shaded
            grad = _trilinear(voxel_gradients(data, spacing), c, f)
            lit = rgba_s[ridx, kidx, 3] > 0
            rr, kk = ridx[lit], kidx[lit]
            rgba_s[rr, kk, :3] = shade(rgba_s[rr, kk, :3], grad[lit], direction[rr], shading)
            # diagnostic: the smallest non-zero gradient among visible samples, relative
            # to (value range / min spacing): a tiny one makes the normal ill-conditioned
            finite = data[np.isfinite(data)]
            scale = (finite.max() - finite.min()) / spacing.min()
            gnorm = np.linalg.norm(grad[lit], axis=-1)
            keep = (rgba_s[rr, kk, 3] > 1e-3) & (gnorm > 0) & np.isfinite(gnorm)
            if scale > 0 and np.any(keep):
                min_rel_grad = float(gnorm[keep].min() / scale)
        rgba, ambiguous = composite_front_to_back(rgba_s, early_termination, threshold_eps)
        return RefResult(rgba.reshape(height, width, 4), None, hits.reshape(height, width),
                         boundary_samples, ambiguous.reshape(height, width), min_rel_grad, extra)

    # --- projections: max / min / mean of the sample values along each ray
    hit = hits > 0
    scalar = np.full(nrays, np.nan)
    if method == "mip":
        scalar[hit] = np.where(sampled, values, -np.inf).max(axis=1)[hit]
    elif method == "minip":
        scalar[hit] = np.where(sampled, values, np.inf).min(axis=1)[hit]
    elif method == "average":
        scalar[hit] = values.sum(axis=1)[hit] / hits[hit]
    # the value is mapped through the table's colour, opacity 1; misses stay transparent
    rgba = np.zeros((nrays, 4))
    rgba[hit, :3] = lookup(table, tf.domain, scalar[hit])[:, :3]
    rgba[hit, 3] = 1.0
    return RefResult(rgba.reshape(height, width, 4), scalar.reshape(height, width),
                     hits.reshape(height, width), boundary_samples,
                     np.zeros((height, width), bool), np.inf, extra)


METHODS = ("composite", "mip", "minip", "average")

"""An independent, slow reference for mesh rendering (numpy only).

It shares nothing with the package but the conventions of shared/DESIGN.md:
rays through pixel centres (§2), and the continuous model of §6 with α and
colour linear between the transfer function's points, clamped to its domain.
For each pixel it intersects the ray with every tetrahedron through the
barycentric coordinates along the ray (each linear in t), sorts the segments
by depth and integrates each one with many small sub-steps (the exact
transmittance of a constant-opacity sub-step, value at its midpoint).
"""

from __future__ import annotations

import numpy as np


def rays(camera, width: int, height: int):
    """(origins (H, W, 3), unit directions (H, W, 3)) by DESIGN §2."""
    pos, foc, up = (np.asarray(v, float) for v in (camera.position, camera.focal_point, camera.view_up))
    f = foc - pos
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    px, py = np.meshgrid(np.arange(width), np.arange(height))
    sx = ((px + 0.5) / width) * 2 - 1
    sy = 1 - ((py + 0.5) / height) * 2
    if camera.projection == "orthographic":
        hh = camera.view_height / 2
        hw = hh * width / height
        o = pos + sx[..., None] * hw * r + sy[..., None] * hh * u
        d = np.broadcast_to(f, o.shape).copy()
    else:
        hh = np.tan(np.radians(camera.fov) / 2)
        hw = hh * width / height
        d = f + sx[..., None] * hw * r + sy[..., None] * hh * u
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        o = np.broadcast_to(pos, d.shape).copy()
    return o, d


def _tf_eval(tf, v):
    lo, hi = tf.domain
    v = np.clip(v, lo, hi)
    c = np.array(tf.colors, float)
    o = np.array(tf.opacities, float)
    rgb = np.stack([np.interp(v, c[:, 0], c[:, k]) for k in (1, 2, 3)], axis=-1)
    return rgb, np.interp(v, o[:, 0], o[:, 1])


def kept_range(planes, o, d):
    """The ray parameters [lo, hi] that every clip plane ``(q, n)`` keeps
    (``n · (p - q) >= 0``, DESIGN §6), lo > hi when none."""
    lo, hi = 0.0, np.inf
    for q, n in planes:
        q, n = np.asarray(q, float), np.asarray(n, float)
        c, s = n @ (o - q), n @ d
        if s > 0:
            lo = max(lo, -c / s)
        elif s < 0:
            hi = min(hi, -c / s)
        elif c < 0:
            return np.inf, -np.inf
    return lo, hi


def segments(points, tets, values, per_cell, o, d, planes=()):
    """Segments (t0, t1, v0, v1) of one ray through every tetrahedron it crosses
    (the parts the clip planes keep), sorted."""
    p = points[tets]
    p0 = p[:, 0]
    m = np.stack([p[:, 1] - p0, p[:, 2] - p0, p[:, 3] - p0], axis=-1)  # columns
    minv = np.linalg.inv(m)
    a = np.einsum("mij,mj->mi", minv, o - p0)
    b = np.einsum("mij,j->mi", minv, d)
    a = np.concatenate([1 - a.sum(1, keepdims=True), a], axis=1)
    b = np.concatenate([-b.sum(1, keepdims=True), b], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        root = -a / b
    lo = np.where(b > 0, root, -np.inf).max(axis=1)
    hi = np.where(b < 0, root, np.inf).min(axis=1)
    flat_out = ((b == 0) & (a < 0)).any(axis=1)
    keep_lo, keep_hi = kept_range(planes, o, d)
    lo = np.maximum(lo, keep_lo)
    hi = np.minimum(hi, keep_hi)
    ok = (hi > lo) & ~flat_out
    idx = np.flatnonzero(ok)
    t0, t1 = lo[idx], hi[idx]
    if per_cell:
        v0 = v1 = values[idx]
    else:
        vv = values[tets[idx]]
        v0 = ((a[idx] + b[idx] * t0[:, None]) * vv).sum(1)
        v1 = ((a[idx] + b[idx] * t1[:, None]) * vv).sum(1)
    order = np.argsort(t0)
    return t0[order], t1[order], v0[order], v1[order]


def render(points, tets, values, camera, tf, width, height, unit_distance, method="composite",
           per_cell=False, substeps=48, clip_planes=()):
    """Premultiplied RGBA (H, W, 4) for composite, else (value (H, W), hit (H, W) bool)."""
    points = np.asarray(points, float)
    tets = np.asarray(tets, np.int64)
    values = np.asarray(values, float)
    o, d = rays(camera, width, height)
    out = np.zeros((height, width, 4))
    val = np.full((height, width), np.nan)
    for y in range(height):
        for x in range(width):
            t0, t1, v0, v1 = segments(points, tets, values, per_cell, o[y, x], d[y, x], clip_planes)
            if len(t0) == 0:
                continue
            if method == "mip":
                val[y, x] = np.maximum(v0, v1).max()
                continue
            if method == "minip":
                val[y, x] = np.minimum(v0, v1).min()
                continue
            if method == "average":
                ln = t1 - t0
                val[y, x] = (ln * (v0 + v1) / 2).sum() / ln.sum()
                continue
            f = (np.arange(substeps) + 0.5) / substeps
            v = v0[:, None] + (v1 - v0)[:, None] * f
            ds = ((t1 - t0) / substeps)[:, None] * np.ones_like(f)
            rgb, alpha = _tf_eval(tf, v.ravel())
            kappa = -np.log1p(-np.minimum(alpha, 1 - 1e-15)) / unit_distance
            a = 1 - np.exp(-kappa * ds.ravel())
            trans = np.concatenate([[1.0], np.cumprod(1 - a)[:-1]])
            out[y, x, :3] = (trans[:, None] * a[:, None] * rgb).sum(0)
            out[y, x, 3] = 1 - np.prod(1 - a)
    return out if method == "composite" else val

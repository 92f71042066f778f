"""Built-in volumes: procedural, so tests have exact values and nothing is downloaded.

* :func:`marschner_lobb`: the Marschner–Lobb test signal (fM = 6, α = 0.25 on
  [-1, 1]³), a standard probe of reconstruction quality, at any size;
* :func:`ct_phantom`: a CT-like head of several materials in Hounsfield units
  (int16, anisotropic spacing), in the spirit of the Shepp–Logan phantom;
* :func:`time_varying`: a small time series of moving, pulsing blobs.

Large sizes are generated slab by slab, never through full-size temporaries.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from .errors import SceneError
from .model.volume import Volume


def marschner_lobb_function(x, y, z, fm: float = 6.0, alpha: float = 0.25):
    """rho(x, y, z) = (1 - sin(pi z / 2) + alpha (1 + rho_r(sqrt(x² + y²)))) / (2 (1 + alpha)),
    rho_r(r) = cos(2 pi fM cos(pi r / 2)); values in [0, 1]."""
    r = np.sqrt(x * x + y * y)
    rho_r = np.cos(2 * np.pi * fm * np.cos(np.pi * r / 2))
    return (1 - np.sin(np.pi * z / 2) + alpha * (1 + rho_r)) / (2 * (1 + alpha))


def _check_size(n: int, what: str, low: int = 2) -> int:
    if int(n) != n or n < low:
        raise SceneError(f"{what}: size must be an integer >= {low}, got {n!r}")
    return int(n)


def marschner_lobb_array(n: int = 64, dtype=np.float32, fm: float = 6.0, alpha: float = 0.25,
                         out: np.ndarray | None = None) -> np.ndarray:
    """The Marschner–Lobb signal sampled at ``n`` points per axis on [-1, 1]³, indexed [z, y, x].

    Integer dtypes are scaled to their full range.  ``out`` (e.g. a memory map)
    receives the data slab by slab.
    """
    n = _check_size(n, "marschner_lobb")
    dt = np.dtype(dtype)
    if out is None:
        out = np.empty((n, n, n), dt)
    c = np.linspace(-1.0, 1.0, n)
    yy, xx = np.meshgrid(c, c, indexing="ij")
    r = np.sqrt(xx * xx + yy * yy)
    radial = alpha * (1 + np.cos(2 * np.pi * fm * np.cos(np.pi * r / 2)))
    scale = float(np.iinfo(dt).max) if dt.kind in "ui" else 1.0
    for k, z in enumerate(c):
        slab = (1 - math.sin(math.pi * z / 2) + radial) / (2 * (1 + alpha))
        if dt.kind in "ui":
            out[k] = np.rint(slab * scale).astype(dt)
        else:
            out[k] = slab
    return out


def marschner_lobb(n: int = 64, dtype=np.float32) -> Volume:
    """Marschner–Lobb on [-1, 1]³ as a :class:`Volume` (spacing 2 / (n - 1), origin -1)."""
    s = 2.0 / (_check_size(n, "marschner_lobb") - 1)
    return Volume(marschner_lobb_array(n, dtype), spacing=(s, s, s), origin=(-1.0, -1.0, -1.0),
                  name=f"marschner-lobb-{n}")


# (centre x, y, z in [-1, 1] units, semi-axes a, b, c, rotation about z in degrees, HU)
_HEAD = (
    ((0.0, 0.0, 0.0), (0.69, 0.92, 0.81), 0.0, 1000.0),        # skull (bone)
    ((0.0, -0.0184, 0.0), (0.6624, 0.874, 0.78), 0.0, 40.0),   # brain
    ((0.22, 0.0, -0.25), (0.11, 0.31, 0.22), -18.0, 10.0),     # ventricle (CSF)
    ((-0.22, 0.0, -0.25), (0.16, 0.41, 0.28), 18.0, 10.0),     # ventricle (CSF)
    ((0.0, 0.35, -0.25), (0.21, 0.25, 0.41), 0.0, 60.0),       # grey-matter-like
    ((0.0, 0.1, -0.25), (0.046, 0.046, 0.05), 0.0, 70.0),      # small lesion
    ((-0.08, -0.605, -0.25), (0.046, 0.023, 0.05), 0.0, 300.0),  # calcification
    ((0.06, -0.605, -0.25), (0.023, 0.023, 0.02), 0.0, 300.0),
    ((0.06, -0.105, 0.625), (0.056, 0.04, 0.1), 0.0, 120.0),   # enhancing tumour
)


def ct_phantom(n: int = 128, dtype=np.int16) -> Volume:
    """A CT-like head: air (-1000 HU), skull (~1000), brain (40), CSF (10), lesions.

    dims (x, y, z) = (n, n, 3n/4) with spacing (0.9, 0.9, 1.2) mm: non-cubic and
    anisotropic on purpose.
    """
    n = _check_size(n, "ct_phantom", 8)
    nz = max(2, (3 * n) // 4)
    dt = np.dtype(dtype)
    if dt not in (np.dtype(np.int16), np.dtype(np.float32)):
        raise SceneError(f"ct_phantom: dtype must be int16 or float32, got {dt}")
    sx, sz = 0.9, 1.2
    xs = np.linspace(-1, 1, n)
    zs = np.linspace(-1, 1, nz)
    out = np.empty((nz, n, n), dt)
    yy, xx = np.meshgrid(xs, xs, indexing="ij")
    rng = np.random.default_rng(7)
    voxel = 2.0 / (n - 1)  # one voxel in the phantom's [-1, 1] units

    def coverage(q, radius):
        # partial-volume coverage of an ellipsoid boundary, about one voxel wide:
        # smooth edges, as a scanner's point spread gives, and no staircase
        d = (np.sqrt(q) - 1.0) * radius
        return np.clip(0.5 - d / voxel, 0.0, 1.0)

    for k, z in enumerate(zs):
        slab = np.full((n, n), -1000.0)
        # soft tissue (skin and fat) around the skull
        shell = coverage((xx / 0.73) ** 2 + (yy / 0.96) ** 2 + (z / 0.86) ** 2, 0.73)
        slab += shell * (-80.0 + 1000.0)
        for (cx, cy, cz), (a, b, c), rot, hu in _HEAD:
            th = math.radians(rot)
            dx, dy = xx - cx, yy - cy
            u = dx * math.cos(th) + dy * math.sin(th)
            v = -dx * math.sin(th) + dy * math.cos(th)
            m = coverage((u / a) ** 2 + (v / b) ** 2 + ((z - cz) / c) ** 2, min(a, b, c))
            slab = slab * (1.0 - m) + hu * m
        slab += rng.normal(0.0, 4.0, slab.shape) * (slab > -900)
        out[k] = np.rint(slab).astype(dt) if dt.kind == "i" else slab
    return Volume(out, spacing=(sx, sx, sz), origin=(0.0, 0.0, 0.0), name=f"ct-phantom-{n}")


def time_varying_array(n: int = 32, steps: int = 8) -> np.ndarray:
    """A [t, z, y, x] float32 series: three Gaussian blobs orbiting and pulsing in [-1, 1]³."""
    n = _check_size(n, "time_varying")
    steps = _check_size(steps, "time_varying steps", 1)
    c = np.linspace(-1.0, 1.0, n, dtype=np.float32)
    zz, yy, xx = np.meshgrid(c, c, c, indexing="ij")
    out = np.empty((steps, n, n, n), np.float32)
    for t in range(steps):
        ph = 2 * math.pi * t / steps
        field = np.zeros_like(xx)
        for j in range(3):
            a = ph + j * 2 * math.pi / 3
            cx, cy, cz = 0.5 * math.cos(a), 0.5 * math.sin(a), 0.3 * math.sin(2 * a)
            width = 0.25 + 0.08 * math.sin(ph + j)
            field += np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2 + (zz - cz) ** 2) / (2 * width ** 2))
        out[t] = field
    return out


def time_varying(n: int = 32, steps: int = 8) -> list[Volume]:
    """:func:`time_varying_array` as one :class:`Volume` per step on [-1, 1]³."""
    arr = time_varying_array(n, steps)
    s = 2.0 / (n - 1)
    return [Volume(arr[t], spacing=(s, s, s), origin=(-1.0, -1.0, -1.0), name=f"time-varying-{n}[{t}]")
            for t in range(arr.shape[0])]


def write_chunked_field(path: str, n: int, chunks: int = 64) -> str:
    """A smooth uint16 field of ``n``³ voxels written to a Zarr (format 2) array
    in zstd chunks of ``chunks``³, slab by slab (memory: one slab), for
    out-of-core tests and benchmarks; returns ``path``."""
    import numcodecs

    from ._optional import require
    zarr = require("zarr", "writing a chunked Zarr field")
    a = zarr.open_array(path, mode="w", shape=(n, n, n), chunks=(chunks,) * 3, dtype=np.uint16,
                        compressor=numcodecs.Zstd(level=1), zarr_format=2)
    x = np.linspace(-1, 1, n, dtype=np.float32)
    for z0 in range(0, n, chunks):
        z = x[z0:z0 + chunks, None, None]
        f = np.sin(3 * x[None, None, :] + 1) * np.cos(2 * x[None, :, None]) + np.sin(4 * z) * 0.5 + z * 0.7
        a[z0:z0 + chunks] = np.rint((f + 2.2) * 12000).astype(np.uint16)
    return path


#: Demo volumes by name: (builder(size), default size, what it is)
DEMOS: dict[str, tuple[Callable[[int], Volume], int, str]] = {
    "marschner-lobb": (marschner_lobb, 128, "Marschner–Lobb test signal, float32 on [-1, 1]³"),
    "ct-phantom": (ct_phantom, 128, "CT-like head phantom, int16 HU, anisotropic spacing"),
    "time-varying": (lambda n: time_varying(n, 8)[0], 64, "first step of the blob time series"),
}

_ALIASES = {"ml": "marschner-lobb", "marschner_lobb": "marschner-lobb", "ct": "ct-phantom",
            "head": "ct-phantom", "blobs": "time-varying"}


def demo(name: str, size: int | None = None) -> Volume:
    """A demo volume by name (see :data:`DEMOS`)."""
    key = _ALIASES.get(name, name)
    if key not in DEMOS:
        raise SceneError(f"unknown demo {name!r}; choose one of {', '.join(DEMOS)}")
    build, default, _ = DEMOS[key]
    return build(default if size is None else size)

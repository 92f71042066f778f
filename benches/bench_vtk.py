"""diaphane against VTK's CPU ray caster on one scene, interleaved in one run.

The scene (fixed here, used by both renderers): the Marschner-Lobb field on
[-1, 1]^3 sampled at 256^3 float32 points, a transfer function whose opacity
lives only in three narrow bands of the value range, a perspective camera 7 units
from the centre at 30 degrees elevation with a 30 degree view angle, samples every
half voxel, no shading, the same number of threads for both.

What is measured, per image size (see benches/README.md for the reasoning):

- frame times, the two renderers interleaved frame by frame (the order flips
  every pair, so neither always runs on a cache the other has just warmed) after
  one untimed warm-up frame each; medians are reported.  diaphane: the wall time
  of ``diaphane.render(...)`` from Python (and its own ``stats["seconds"]``).
  VTK: the ray casting alone (``cast``), the mapper's whole render including
  drawing its image (``draw``), and ``vtkRenderWindow.Render()`` (``wall``).
  The headline ratio is diaphane's wall time over VTK's ``cast``, the
  comparison least favourable to diaphane.
- image quality: PSNR of each 8-bit RGB image against two high-sample-rate
  references of the same view, one rendered by diaphane (step 0.05 voxel, early
  termination off) and one by VTK (sample distance 0.05 voxel), so neither
  renderer is judged only against itself.
- agreement: the mean absolute difference, in 8-bit units over all pixels and
  channels, between diaphane's image and VTK's.

VTK's image is its ray-cast image read from the mapper; the framebuffer image
(which VTK's display step resamples by up to half a pixel, see vtk_peer.py) is
reported beside it.  ``--independent-ref`` adds a third, slow reference from a
float64 numpy ray caster that is neither renderer.

Usage::

    .venv/bin/python benches/bench_vtk.py --sizes 512,1024 --reps 10 --threads 2
"""

from __future__ import annotations

import argparse
import datetime
import gc
import json
import math
import os
import platform
import struct
import sys
import time
import zlib
from dataclasses import dataclass

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
N = 256
STEP_VOXELS = 0.5
REF_STEP_VOXELS = 0.05
EARLY_TERMINATION = 0.99

# The transfer function, in data units (the field lies in [0, 1]).  Opacity is
# per voxel step (min spacing).  Three triangular bands 0.04 wide; everything
# else is fully transparent, so most samples are empty and both renderers'
# empty-space skipping matters, as it does in real use.
BANDS = ((0.30, 0.55), (0.50, 0.75), (0.70, 0.65))  # (centre, peak opacity)
BAND_HALF_WIDTH = 0.02
COLORS = (
    (0.00, 0.10, 0.20, 0.90),
    (0.30, 0.10, 0.70, 1.00),
    (0.50, 0.95, 0.95, 0.85),
    (0.70, 1.00, 0.55, 0.10),
    (1.00, 0.85, 0.10, 0.10),
)


def opacity_points():
    pts = [(0.0, 0.0)]
    for c, a in BANDS:
        pts += [(c - BAND_HALF_WIDTH, 0.0), (c, a), (c + BAND_HALF_WIDTH, 0.0)]
    pts.append((1.0, 0.0))
    return tuple(pts)


def marschner_lobb(n: int = N, alpha: float = 0.25, f_m: float = 6.0) -> np.ndarray:
    """rho(x, y, z) on [-1, 1]^3 at n points per axis, float32 [z, y, x]."""
    t = np.linspace(-1.0, 1.0, n)
    z = t[:, None, None]
    y = t[None, :, None]
    x = t[None, None, :]
    r = np.sqrt(x * x + y * y)
    rho_r = np.cos(2.0 * np.pi * f_m * np.cos(np.pi * r / 2.0))
    rho = (1.0 - np.sin(np.pi * z / 2.0) + alpha * (1.0 + rho_r)) / (2.0 * (1.0 + alpha))
    return np.ascontiguousarray(rho, dtype=np.float32)


@dataclass
class Scene:
    volume: np.ndarray
    spacing: tuple
    origin: tuple
    unit: float
    colors: tuple
    opacities: tuple
    view: object  # vtk_peer.View
    step_voxels: float
    volume_source: str


def make_scene(volume: np.ndarray | None = None, source: str = "benches/bench_vtk.py") -> Scene:
    sys.path.insert(0, HERE)
    from vtk_peer import View

    if volume is None:
        volume = marschner_lobb(N)
    s = 2.0 / (volume.shape[2] - 1)
    elev = math.radians(30.0)
    view = View(
        position=(0.0, -7.0 * math.cos(elev), 7.0 * math.sin(elev)),
        focal_point=(0.0, 0.0, 0.0),
        view_up=(0.0, 0.0, 1.0),
        fov=30.0,
    )
    return Scene(
        volume=volume,
        spacing=(s, s, s),
        origin=(-1.0, -1.0, -1.0),
        unit=s,
        colors=COLORS,
        opacities=opacity_points(),
        view=view,
        step_voxels=STEP_VOXELS,
        volume_source=source,
    )


def independent_reference(sc: Scene, width: int, height: int, step_voxels: float) -> np.ndarray:
    """A float64 numpy ray caster, independent of both renderers: the neutral judge.

    Rays from the eye through pixel centres (row 0 = top), samples at t_k = k * dt
    from the eye inside the closed box, trilinear interpolation, the transfer
    function interpolated from its points, opacity corrected for the step, front
    to back with no early termination; RGB over black, rounded to 8 bits.  Slow
    (one numpy pass per sample index): ~20 s at 256^2 and 0.05 voxel here.
    """
    vol = sc.volume.astype(np.float64)
    nz, ny, nx = vol.shape
    dims = np.array([nx, ny, nz])
    spacing = np.asarray(sc.spacing, np.float64)
    origin = np.asarray(sc.origin, np.float64)
    eye = np.asarray(sc.view.position, np.float64)
    fwd = np.asarray(sc.view.focal_point, np.float64) - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, np.asarray(sc.view.view_up, np.float64))
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    half = math.tan(math.radians(sc.view.fov) / 2.0)
    px, py = np.meshgrid(np.arange(width), np.arange(height))
    sx = ((px + 0.5) / width * 2.0 - 1.0) * half * (width / height)
    sy = (1.0 - (py + 0.5) / height * 2.0) * half
    d = fwd + sx[..., None] * right + sy[..., None] * up
    d = (d / np.linalg.norm(d, axis=-1, keepdims=True)).reshape(-1, 3)
    lo, hi = origin, origin + (dims - 1) * spacing
    with np.errstate(divide="ignore", invalid="ignore"):
        ta, tb = (lo - eye) / d, (hi - eye) / d
    t_in = np.max(np.where(d != 0, np.minimum(ta, tb), -np.inf), axis=1)
    t_out = np.min(np.where(d != 0, np.maximum(ta, tb), np.inf), axis=1)
    dt = step_voxels * float(spacing.min())
    k_lo = np.ceil(np.maximum(t_in, 0.0) / dt)
    k_hi = np.floor(t_out / dt)
    rays = np.nonzero(k_hi >= k_lo)[0]
    cv = np.array([c[0] for c in sc.colors])
    crgb = np.array([c[1:] for c in sc.colors])
    ov = np.array([o[0] for o in sc.opacities])
    oa = np.array([o[1] for o in sc.opacities])
    color = np.zeros((d.shape[0], 3))
    alpha = np.zeros(d.shape[0])
    for k in range(int(k_lo[rays].min()), int(k_hi[rays].max()) + 1):
        m = rays[(k_lo[rays] <= k) & (k_hi[rays] >= k)]
        if m.size == 0:
            continue
        g = np.clip((eye + (k * dt) * d[m] - origin) / spacing, 0.0, dims - 1)
        i = np.minimum(np.floor(g).astype(np.intp), dims - 2)
        f = g - i
        x, y, z = i[:, 0], i[:, 1], i[:, 2]
        fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]

        def lerp_x(zz, yy):
            return vol[zz, yy, x] * (1 - fx) + vol[zz, yy, x + 1] * fx

        v = ((lerp_x(z, y) * (1 - fy) + lerp_x(z, y + 1) * fy) * (1 - fz)
             + (lerp_x(z + 1, y) * (1 - fy) + lerp_x(z + 1, y + 1) * fy) * fz)
        a = 1.0 - (1.0 - np.interp(v, ov, oa)) ** step_voxels
        w = (1.0 - alpha[m]) * a
        color[m] += w[:, None] * np.stack([np.interp(v, cv, crgb[:, j]) for j in range(3)], 1)
        alpha[m] += w
    return np.clip(np.rint(color.reshape(height, width, 3) * 255.0), 0, 255).astype(np.uint8)


def save_png(path: str, rgb: np.ndarray) -> None:
    """Write an H x W x 3 uint8 image as PNG (zlib only, no imaging library)."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[i].tobytes() for i in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data))
            + tag
            + data
            + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)
        )

    png = (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
        + chunk(b"IDAT", zlib.compress(raw, 6))
        + chunk(b"IEND", b"")
    )
    with open(path, "wb") as f:
        f.write(png)


def psnr(img: np.ndarray, ref: np.ndarray) -> float:
    mse = np.mean((img.astype(np.float64) - ref.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else float(10.0 * np.log10(255.0**2 / mse))


def psnr_footprint(img: np.ndarray, ref: np.ndarray, mask: np.ndarray) -> float:
    """PSNR over the pixels in ``mask`` only (where either reference is not black)."""
    d = img.astype(np.float64)[mask] - ref.astype(np.float64)[mask]
    mse = np.mean(d**2) if d.size else 0.0
    return float("inf") if mse == 0 else float(10.0 * np.log10(255.0**2 / mse))


def mad(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.mean(np.abs(a.astype(np.int16) - b.astype(np.int16))))


def diff_image(a: np.ndarray, b: np.ndarray, gain: float = 8.0) -> np.ndarray:
    """|a - b| per channel, amplified by ``gain`` and clipped, for looking at."""
    d = np.abs(a.astype(np.int16) - b.astype(np.int16)).astype(np.float64) * gain
    return np.clip(d, 0, 255).astype(np.uint8)


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def median(xs):
    return float(np.median(np.asarray(xs, dtype=np.float64)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="512,1024", help="square image sizes, comma-separated")
    ap.add_argument("--reps", type=int, default=10, help="timed frames per renderer per size")
    ap.add_argument("--threads", type=int, default=os.cpu_count(), help="threads for both")
    ap.add_argument("--out", default="bench-results/vtk", help="folder for JSON and PNGs")
    ap.add_argument("--ref-step", type=float, default=REF_STEP_VOXELS,
                    help="reference step in voxels (both references)")
    ap.add_argument("--independent-ref", action="store_true",
                    help="also score against a float64 numpy ray caster (slow: minutes at 1024^2)")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",") if s]
    T = int(args.threads)
    os.makedirs(args.out, exist_ok=True)

    sys.path.insert(0, HERE)
    import vtk_peer

    import diaphane

    # diaphane.datasets.marschner_lobb(n) returns a diaphane.Volume; its array is
    # the [z, y, x] float32 field both renderers get.
    ml = diaphane.datasets.marschner_lobb(N)
    volume = np.asarray(ml.array if isinstance(ml, diaphane.Volume) else ml)
    own = marschner_lobb(N)
    ml_max_diff = float(np.max(np.abs(volume.astype(np.float64) - own)))
    sc = make_scene(np.ascontiguousarray(volume, dtype=np.float32),
                    "diaphane.datasets.marschner_lobb(256)")

    vs = vtk_peer.VtkScene(sc.volume, sc.spacing, sc.origin, sc.colors, sc.opacities, T)
    d_vol = diaphane.Volume(sc.volume, spacing=sc.spacing, origin=sc.origin)
    d_cam = diaphane.Camera(sc.view.position, sc.view.focal_point, sc.view.view_up,
                            fov=sc.view.fov)
    d_tf = diaphane.TransferFunction(colors=list(sc.colors), opacities=list(sc.opacities))

    def d_render(size, step, early_termination):
        t0 = time.perf_counter()
        img = diaphane.render(d_vol, d_cam, d_tf, size, size, step=step, method="composite",
                              shading=False, early_termination=early_termination, threads=T)
        return img, time.perf_counter() - t0

    record = {
        "benchmark": "bench_vtk",
        "command": " ".join([os.path.basename(sys.executable)] + sys.argv),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": {"cpu": cpu_model(), "cores": os.cpu_count(), "python": platform.python_version()},
        "versions": {"vtk": vtk_peer.VTK_VERSION,
                     "diaphane": getattr(diaphane, "__version__", "unknown"),
                     "numpy": np.__version__},
        "scene": {
            "volume": f"Marschner-Lobb {N}^3 float32 ({sc.volume_source})",
            "ml_max_abs_diff_vs_bench_formula": ml_max_diff,
            "spacing": sc.spacing, "origin": sc.origin,
            "colors": sc.colors, "opacities": sc.opacities,
            "opacity_unit_distance": sc.unit,
            "camera": {"position": sc.view.position, "focal_point": sc.view.focal_point,
                       "view_up": sc.view.view_up, "fov_deg": sc.view.fov},
            "step_voxels": sc.step_voxels, "sample_distance": sc.step_voxels * sc.unit,
            "shading": False, "threads": T,
            "diaphane_early_termination": EARLY_TERMINATION,
            "vtk_early_termination": "fixed: remaining transparency < 255/32767 (opacity > 0.9922)",
            "ref_step_voxels": args.ref_step,
        },
        "reps": args.reps,
        "sizes": {},
    }

    rows = []
    for size in sizes:
        vs.set_view(sc.view, size, size, sc.step_voxels * sc.unit)
        d_render(size, sc.step_voxels, EARLY_TERMINATION)
        vs.frame()

        d_wall, d_sec, d_samples, v_times = [], [], [], []
        gc.collect()
        gc.disable()
        try:
            for i in range(args.reps):
                for who in (("d", "v") if i % 2 == 0 else ("v", "d")):
                    if who == "d":
                        img, wall = d_render(size, sc.step_voxels, EARLY_TERMINATION)
                        d_wall.append(wall)
                        d_sec.append(float(img.stats["seconds"]))
                        d_samples.append(int(img.stats["samples"]))
                    else:
                        v_times.append(vs.frame())
        finally:
            gc.enable()

        d_img = img.to_uint8(background=(0, 0, 0))
        v_img = vs.image("raycast")
        v_fb = vs.image("framebuffer")

        ref_d_img, ref_d_wall = d_render(size, args.ref_step, None)
        ref_d = ref_d_img.to_uint8(background=(0, 0, 0))
        vs.set_view(sc.view, size, size, args.ref_step * sc.unit)
        ref_v_time = vs.frame()
        ref_v = vs.image("raycast")
        ref_v_fb = vs.image("framebuffer")

        v_cast = median([t["cast"] for t in v_times])
        v_draw = median([t["draw"] for t in v_times])
        v_wall = median([t["wall"] for t in v_times])
        dw = median(d_wall)
        sps_core = median([n / s for n, s in zip(d_samples, d_sec)]) / T

        ref_i = None
        if args.independent_ref:
            t0 = time.perf_counter()
            ref_i = independent_reference(sc, size, size, args.ref_step)
            ref_i_s = time.perf_counter() - t0

        mask = (ref_d.max(axis=2) > 0) | (ref_v.max(axis=2) > 0)
        entry = {
            "diaphane": {
                "wall_s": d_wall, "stats_seconds": d_sec, "samples": d_samples,
                "median_wall_s": dw, "median_stats_s": median(d_sec),
                "samples_per_s_per_core": sps_core,
            },
            "vtk": {
                "frames": v_times, "median_cast_s": v_cast, "median_draw_s": v_draw,
                "median_wall_s": v_wall,
            },
            "ratio_diaphane_over_vtk": {"vs_cast": dw / v_cast, "vs_draw": dw / v_draw,
                                        "vs_wall": dw / v_wall},
            "reference_render_s": {"diaphane_wall": ref_d_wall, "vtk": ref_v_time},
            "psnr_db": {
                "diaphane_vs_ref_diaphane": psnr(d_img, ref_d),
                "diaphane_vs_ref_vtk": psnr(d_img, ref_v),
                "vtk_vs_ref_diaphane": psnr(v_img, ref_d),
                "vtk_vs_ref_vtk": psnr(v_img, ref_v),
                "vtk_framebuffer_vs_ref_diaphane": psnr(v_fb, ref_d),
                "vtk_framebuffer_vs_ref_vtk_framebuffer": psnr(v_fb, ref_v_fb),
                "ref_diaphane_vs_ref_vtk": psnr(ref_d, ref_v),
            },
            "psnr_footprint_db": {
                "footprint_fraction": float(mask.mean()),
                "diaphane_vs_ref_diaphane": psnr_footprint(d_img, ref_d, mask),
                "diaphane_vs_ref_vtk": psnr_footprint(d_img, ref_v, mask),
                "vtk_vs_ref_diaphane": psnr_footprint(v_img, ref_d, mask),
                "vtk_vs_ref_vtk": psnr_footprint(v_img, ref_v, mask),
            },
            "mean_abs_diff_8bit": {
                "diaphane_vs_vtk": mad(d_img, v_img),
                "diaphane_vs_vtk_framebuffer": mad(d_img, v_fb),
                "ref_diaphane_vs_ref_vtk": mad(ref_d, ref_v),
            },
            "mean_signed_diff_8bit_diaphane_minus_vtk":
                float(np.mean(d_img.astype(np.float64) - v_img)),
        }
        if ref_i is not None:
            entry["independent_reference"] = {
                "what": "float64 numpy ray caster, no early termination",
                "step_voxels": args.ref_step, "seconds": ref_i_s,
                "psnr_db": {name: psnr(im, ref_i) for name, im in (
                    ("diaphane", d_img), ("vtk", v_img), ("vtk_framebuffer", v_fb),
                    ("ref_diaphane", ref_d), ("ref_vtk", ref_v))},
            }
            save_png(os.path.join(args.out, f"ref_independent_{size}.png"), ref_i)
        p = entry["psnr_db"]
        entry["targets"] = {
            "time_ratio_le_0.5": entry["ratio_diaphane_over_vtk"]["vs_cast"] <= 0.5,
            "psnr_ge_vtk_vs_ref_diaphane": p["diaphane_vs_ref_diaphane"] >= p["vtk_vs_ref_diaphane"],
            "psnr_ge_vtk_vs_ref_vtk": p["diaphane_vs_ref_vtk"] >= p["vtk_vs_ref_vtk"],
            "mad_le_1.5": entry["mean_abs_diff_8bit"]["diaphane_vs_vtk"] <= 1.5,
        }
        record["sizes"][str(size)] = entry

        for name, im in (("diaphane", d_img), ("vtk", v_img), ("vtk_framebuffer", v_fb),
                         ("ref_diaphane", ref_d), ("ref_vtk", ref_v)):
            save_png(os.path.join(args.out, f"{name}_{size}.png"), im)
        save_png(os.path.join(args.out, f"diff_x8_{size}.png"), diff_image(d_img, v_img))
        rows.append((size, entry))

    with open(os.path.join(args.out, "bench_vtk.json"), "w") as f:
        json.dump(record, f, indent=2)

    print(f"diaphane vs VTK {vtk_peer.VTK_VERSION} vtkFixedPointVolumeRayCastMapper; "
          f"{T} thread(s), {args.reps} interleaved frames each; {cpu_model()}")
    hdr = (f"{'size':>6} {'diaphane ms':>12} {'VTK cast ms':>12} {'VTK draw ms':>12} "
           f"{'ratio':>6} {'Msamp/s/core':>13} {'PSNR d/refD':>11} {'v/refD':>7} "
           f"{'d/refV':>7} {'v/refV':>7} {'MAD d-v':>8}")
    print(hdr)
    for size, e in rows:
        p = e["psnr_db"]
        print(f"{size:>6} {e['diaphane']['median_wall_s'] * 1e3:>12.1f} "
              f"{e['vtk']['median_cast_s'] * 1e3:>12.1f} {e['vtk']['median_draw_s'] * 1e3:>12.1f} "
              f"{e['ratio_diaphane_over_vtk']['vs_cast']:>6.3f} "
              f"{e['diaphane']['samples_per_s_per_core'] / 1e6:>13.1f} "
              f"{p['diaphane_vs_ref_diaphane']:>11.2f} {p['vtk_vs_ref_diaphane']:>7.2f} "
              f"{p['diaphane_vs_ref_vtk']:>7.2f} {p['vtk_vs_ref_vtk']:>7.2f} "
              f"{e['mean_abs_diff_8bit']['diaphane_vs_vtk']:>8.3f}")
    for size, e in rows:
        if "independent_reference" in e:
            q = e["independent_reference"]["psnr_db"]
            print(f"{size}: PSNR vs independent float64 reference: "
                  + ", ".join(f"{k} {v:.2f}" for k, v in q.items()))
    for size, e in rows:
        failed = [k for k, v in e["targets"].items() if not v]
        print(f"{size}: {'all targets met' if not failed else 'not met: ' + ', '.join(failed)}")
    print(f"wrote {os.path.join(args.out, 'bench_vtk.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

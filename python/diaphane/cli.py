"""The ``diaphane`` command line: ``render``, ``info`` and ``bench``.

Errors a user can cause end the command with one line on stderr naming the
problem and exit status 2; no traceback (``--debug`` shows one).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings
from typing import Any, Callable, Sequence

from .errors import DiaphaneError, SceneError


# -- argument parsing helpers --------------------------------------------------

def _floats(n: int, name: str) -> Callable[[str], tuple[float, ...]]:
    def parse(text: str) -> tuple[float, ...]:
        try:
            vals = tuple(float(v) for v in text.replace(" ", "").split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be {n} comma-separated numbers, got {text!r}")
        if len(vals) != n or not all(math.isfinite(v) for v in vals):
            raise argparse.ArgumentTypeError(f"{name} must be {n} comma-separated finite numbers, got {text!r}")
        return vals
    return parse


def _ints(n: int, name: str) -> Callable[[str], tuple[int, ...]]:
    def parse(text: str) -> tuple[int, ...]:
        try:
            vals = tuple(int(v) for v in text.replace(" ", "").split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be {n} comma-separated integers, got {text!r}")
        if len(vals) != n:
            raise argparse.ArgumentTypeError(f"{name} must be {n} comma-separated integers, got {text!r}")
        return vals
    return parse


def _size(text: str) -> tuple[int, int]:
    t = text.lower().replace("×", "x")
    parts = t.split("x") if "x" in t else [t, t]
    try:
        w, h = int(parts[0]), int(parts[1])
    except (ValueError, IndexError):
        raise argparse.ArgumentTypeError(f"size must look like 512x384, got {text!r}")
    if len(parts) != 2 or not (0 < w <= 16384 and 0 < h <= 16384):
        raise argparse.ArgumentTypeError(f"size must be WxH with 1..16384 pixels per side, got {text!r}")
    return w, h


def _early_termination(text: str) -> float | None:
    if text.lower() in ("off", "none", "no", "0"):
        return None
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"early termination must be 'off' or a threshold in (0, 1], got {text!r}")
    if not 0 < v <= 1:
        raise argparse.ArgumentTypeError(f"early termination threshold must be in (0, 1], got {text!r}")
    return v


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def add_input_options(p: argparse.ArgumentParser, series: bool = False) -> None:
    """Where the volume comes from: a file or a built-in demo (shared by every command)."""
    if series:
        p.add_argument("input", nargs="*", help="a 4D file, or the files of the steps (or a glob pattern)")
    else:
        p.add_argument("input", nargs="?", help="volume file or folder (raw, npy, nrrd, nii, h5, zarr, DICOM, ...)")
    p.add_argument("--demo", metavar="NAME", help="a built-in volume instead of INPUT "
                   "(marschner-lobb, ct-phantom, time-varying)")
    p.add_argument("--demo-size", type=_positive_int, metavar="N", help="size of the demo volume")
    p.add_argument("--format", help="input format when the extension does not tell")
    p.add_argument("--dataset", help="dataset / array path inside an HDF5 file or Zarr group")
    p.add_argument("--dims", type=_ints(3, "dims"), metavar="X,Y,Z", help="raw: voxels per axis")
    p.add_argument("--dtype", help="raw: voxel type (uint8, uint16, int16, float32, ...)")
    p.add_argument("--byte-order", choices=("little", "big"), help="raw: byte order")
    p.add_argument("--spacing", type=_floats(3, "spacing"), metavar="SX,SY,SZ", help="override the voxel spacing")
    p.add_argument("--origin", type=_floats(3, "origin"), metavar="OX,OY,OZ", help="override the origin")
    p.add_argument("-t", "--time-step", type=int, default=0, metavar="T", help="time step of a series")
    p.add_argument("--field", metavar="NAME", help="mesh: the point or cell field to render (NAME:0 for a component)")


def add_render_options(p: argparse.ArgumentParser) -> None:
    """Render options shared by ``render`` and, later, ``animate`` and ``serve``."""
    g = p.add_argument_group("image and camera")
    g.add_argument("--size", type=_size, default=(512, 512), metavar="WxH", help="image size (default 512x512)")
    g.add_argument("--azimuth", type=float, default=None, help="degrees about the up axis (default 30)")
    g.add_argument("--elevation", type=float, default=None, help="degrees above the horizon (default 20)")
    g.add_argument("--zoom", type=_positive_float, default=1.0, help="magnification of the fitted view")
    g.add_argument("--fov", type=float, default=30.0, help="vertical field of view in degrees")
    g.add_argument("--orthographic", action="store_true", help="parallel projection")
    g.add_argument("--camera-position", type=_floats(3, "camera position"), metavar="X,Y,Z")
    g.add_argument("--focal-point", type=_floats(3, "focal point"), metavar="X,Y,Z")
    g.add_argument("--view-up", type=_floats(3, "view up"), metavar="X,Y,Z", default=(0.0, 0.0, 1.0))
    g = p.add_argument_group("transfer function")
    g.add_argument("--preset", default=None, help="colour map: grayscale, viridis, magma, inferno, plasma, "
                   "cool-warm, bone, hot")
    g.add_argument("--opacity", default="ramp", help="opacity shape: ramp, linear, flat, bands, high")
    g.add_argument("--max-opacity", type=float, default=None, help="peak opacity per voxel step (default 0.15)")
    g.add_argument("--domain", type=_floats(2, "domain"), metavar="LO,HI",
                   help="value range of the transfer function (default: the data's finite range)")
    g.add_argument("--scene", metavar="FILE", help="scene JSON (camera, transfer function, settings)")
    g.add_argument("--save-scene", metavar="FILE", help="write the scene used to this JSON file")
    g = p.add_argument_group("rendering")
    g.add_argument("--method", default=None, help="composite, mip, minip, average")
    g.add_argument("--step", type=_positive_float, default=None, help="sample step in voxels (default 0.5)")
    g.add_argument("--shading", action="store_true", default=None, help="gradient shading (Blinn-Phong headlight)")
    g.add_argument("--early-termination", type=_early_termination, default=argparse.SUPPRESS, metavar="off|THRESHOLD",
                   help="stop rays at this opacity (default 0.99); off renders exactly")
    g.add_argument("--crop", type=_floats(6, "crop"), metavar="X0,X1,Y0,Y1,Z0,Z1", help="axis-aligned crop box")
    g.add_argument("--crop-space", choices=("world", "voxel"), default="world", help="units of --crop")
    g.add_argument("--background", default=None, help="black, white, #rrggbb or R,G,B in [0, 1]")
    g.add_argument("--threads", type=_positive_int, default=None, help="render threads (default: all cores)")
    g.add_argument("--tile", type=_size, default=None, metavar="WxH",
                   help="task shape in pixels (default: chosen per view, long thin tiles along the "
                        "screen direction nearest in memory)")
    g.add_argument("--renderer", choices=("cpu", "gpu", "auto", "projection"), default="cpu",
                   help="backend: cpu, gpu (wgpu: Vulkan, Metal, DX12), auto (a GPU when there is one) or "
                        "projection (cell projection of the voxel cells)")
    g.add_argument("--unit-distance", type=_positive_float, default=None, metavar="U",
                   help="meshes: world length the opacity is given for (default: the median edge length)")
    g.add_argument("--gpu-budget", type=float, default=None, metavar="MiB", help="GPU memory for the volume")
    g = p.add_argument_group("parallel rendering (under mpiexec, or --ranks N in-process ranks)")
    g.add_argument("--parallel", choices=("sort-last", "sort-first"), default=None,
                   help="sort-last: every rank renders its brick, partial images are composited; "
                        "sort-first: every worker holds the volume, rank 0 hands out strips or tiles")
    g.add_argument("--composite", default="auto", metavar="STRATEGY",
                   help="serial, direct-send, binary-swap, radix-k, tree or auto (default)")
    g.add_argument("--radix-k", type=_positive_int, default=None, metavar="K", help="radix-k group size bound")
    g.add_argument("--split", choices=("kd", "grid"), default="kd", help="brick decomposition (default kd)")
    g.add_argument("--ranks", type=_positive_int, default=1,
                   help="without mpiexec: run this many ranks as threads of one process")
    g.add_argument("--scheme", choices=("simple", "preassign", "pipelined"), default="pipelined",
                   help="sort-first assignment: simple, pre-assignment, or pipelined (frames in flight)")
    g.add_argument("--frames-in-flight", type=_positive_int, default=2, help="sort-first pipelined: k")
    g.add_argument("--mode", choices=("strips", "tiles"), default="strips", help="sort-first work division")
    g.add_argument("--subtask", type=_size, default=(64, 64), metavar="WxH", help="sort-first tile size")
    g.add_argument("--alpha", type=float, default=0.9, help="sort-first balancing: forgetting factor")


# -- building what the options describe ---------------------------------------

def _input_request(args: argparse.Namespace) -> tuple[Any, str | None, dict]:
    """What the options ask to load: ``(demo volume, None, {})`` or ``(None,
    path, reader options)``."""
    from . import datasets
    if args.demo and args.input:
        raise SceneError("give either INPUT or --demo, not both")
    if args.demo:
        return datasets.demo(args.demo, args.demo_size), None, {}
    if not args.input:
        raise SceneError("no input: give a volume file or --demo NAME (e.g. --demo marschner-lobb)")
    options: dict[str, Any] = {}
    for key in ("dims", "dtype", "spacing", "origin", "byte_order"):
        v = getattr(args, key, None)
        if v is not None:
            options[key] = v
    if args.dataset:
        options["dataset"] = args.dataset
    path = args.input
    if isinstance(path, list):
        if len(path) != 1:
            raise SceneError(f"expected one volume, got {len(path)} files (a time series needs --series)")
        path = path[0]
    return None, path, options


def load_volume(args: argparse.Namespace):
    from .io import open_volume
    from .mesh import is_mesh_path, open_mesh
    demo, path, options = _input_request(args)
    if demo is not None:
        return demo
    if args.format == "mesh" or (args.format is None and is_mesh_path(path)):
        return open_mesh(path, field=args.field)
    return open_volume(path, format=args.format, t=args.time_step, **options)


def build_scene(args: argparse.Namespace, volume):
    from .camera import Camera, DEFAULT_AZIMUTH, DEFAULT_ELEVATION
    from .render import default_transfer_function, method_info
    from .scene import Scene
    from .transfer import TransferFunction
    w, h = args.size
    scene = Scene.load(args.scene) if args.scene else None
    if scene is not None:
        camera, tf = scene.camera, scene.transfer_function
        if args.size != (512, 512):
            scene.width, scene.height = w, h
    else:
        camera = tf = None
    if camera is None or args.azimuth is not None or args.elevation is not None or args.camera_position:
        if args.camera_position:
            focal = args.focal_point or volume.center
            if args.orthographic:
                camera = Camera(args.camera_position, focal, args.view_up, projection="orthographic",
                                view_height=volume.diagonal)
            else:
                camera = Camera(args.camera_position, focal, args.view_up, fov=args.fov)
        else:
            camera = Camera.fit(volume, azimuth=DEFAULT_AZIMUTH if args.azimuth is None else args.azimuth,
                                elevation=DEFAULT_ELEVATION if args.elevation is None else args.elevation,
                                fov=args.fov, projection="orthographic" if args.orthographic else "perspective",
                                aspect=w / h)
    if args.zoom != 1.0:
        camera = camera.zoom(args.zoom)
    if tf is None or args.preset or args.domain or args.max_opacity is not None:
        domain = args.domain
        if domain is None:
            domain = default_transfer_function(volume).domain
        if args.preset or args.max_opacity is not None or args.opacity != "ramp":
            tf = TransferFunction.preset(args.preset or "grayscale", domain, args.opacity,
                                         0.15 if args.max_opacity is None else args.max_opacity)
        else:
            tf = TransferFunction.default(domain)
    if scene is None:
        scene = Scene(camera=camera, transfer_function=tf, width=w, height=h)
    scene.camera, scene.transfer_function = camera, tf
    if args.method is not None:
        scene.method = method_info(args.method)["name"]
    if args.step is not None:
        scene.step = args.step
    if args.shading:
        scene.shading = True
    if hasattr(args, "early_termination"):
        scene.early_termination = args.early_termination
    if args.crop is not None:
        c = args.crop
        scene.crop = ((c[0], c[2], c[4]), (c[1], c[3], c[5]))
        scene.crop_space = args.crop_space
    if args.background is not None:
        bg = args.background
        scene.background = _floats(3, "background")(bg) if "," in bg else bg
    return scene


class Progress:
    """A one-line progress bar on stderr, shown only for renders longer than half a second."""

    def __init__(self, label: str, enabled: bool) -> None:
        self.label = label
        self.enabled = enabled and sys.stderr.isatty()
        self.start = time.perf_counter()
        self.shown = False

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled or total <= 0:
            return
        elapsed = time.perf_counter() - self.start
        if elapsed < 0.5 and not self.shown:
            return
        self.shown = True
        frac = done / total
        bar = "#" * int(30 * frac)
        eta = elapsed / frac - elapsed if frac > 0 else float("nan")
        sys.stderr.write(f"\r{self.label} [{bar:<30}] {100 * frac:5.1f}%  {elapsed:5.1f}s, ~{eta:4.1f}s left")
        sys.stderr.flush()

    def close(self) -> None:
        if self.shown:
            sys.stderr.write("\r" + " " * 79 + "\r")
            sys.stderr.flush()


def _check_output(path: str, args: argparse.Namespace) -> str:
    out = os.path.abspath(path)
    if not out.lower().endswith(".png"):
        raise SceneError(f"{path}: output images are PNG; give a path ending in .png")
    if args.input and os.path.exists(args.input) and os.path.exists(out) and os.path.samefile(out, args.input):
        raise SceneError(f"{path}: refusing to overwrite the input volume with the image")
    parent = os.path.dirname(out)
    if not os.path.isdir(parent):
        raise SceneError(f"{path}: folder {parent} does not exist")
    return out


# -- commands ------------------------------------------------------------------

class _Domain:
    """What the scene needs of a volume that no rank holds whole: bounds and the
    global value range (reduced across the ranks)."""

    def __init__(self, renderer) -> None:
        import math as _m
        lo = tuple(renderer.origin)
        hi = tuple(o + (n - 1) * s for o, n, s in zip(renderer.origin, renderer.dims, renderer.spacing))
        self.bounds = (lo, hi)
        self.center = tuple(0.5 * (a + b) for a, b in zip(lo, hi))
        self.diagonal = _m.dist(lo, hi)
        self.value_range = renderer.value_range()
        self.dims, self.spacing, self.origin = renderer.dims, renderer.spacing, renderer.origin

    def __repr__(self) -> str:
        return f"<volume dims={self.dims} in bricks>"


def load_source(args: argparse.Namespace):
    """The volume as a source each rank reads its brick from (a demo volume is
    generated on every rank)."""
    from .io import open_source
    demo, path, options = _input_request(args)
    if demo is not None:
        return demo
    return open_source(path, format=args.format, **options)


def _sort_last_rank(comm, args: argparse.Namespace, out: str) -> int:
    from .parallel.sortlast import SortLastRenderer
    t0 = time.perf_counter()
    from .render import resolve_renderer
    renderer = SortLastRenderer(comm, load_source(args), split=args.split, t=args.time_step,
                                renderer=resolve_renderer(args.renderer),
                                gpu_budget=None if args.gpu_budget is None else int(args.gpu_budget * 2**20))
    domain = _Domain(renderer)
    scene = build_scene(args, domain)
    options = {"k": args.radix_k} if args.radix_k else {}
    img = renderer.render(scene.camera, scene.transfer_function, scene.width, scene.height,
                          strategy=args.composite, method=scene.method, step=scene.step, shading=scene.shading,
                          early_termination=scene.early_termination, crop=scene.crop, crop_space=scene.crop_space,
                          threads=args.threads, options=options)
    if img is not None:
        img.save(out, background=scene.background)
        if args.save_scene:
            scene.save(args.save_scene)
        if not args.quiet:
            rec = img.stats["sort_last"]
            print(f"{out}: {img.width}x{img.height} {scene.method} of {domain!r} on {comm.size} ranks "
                  f"({img.stats['strategy']}) in {(time.perf_counter() - t0) * 1e3:.0f} ms "
                  f"(rank 0: render {rec['render'] * 1e3:.0f} ms, composite {rec['composite'] * 1e3:.0f} ms, "
                  f"gather {rec['gather'] * 1e3:.0f} ms)")
    return 0


def _sort_first_rank(comm, args: argparse.Namespace, out: str) -> int:
    from .parallel import sortfirst as sf
    t0 = time.perf_counter()
    volume = load_volume(args)  # every worker holds the whole volume
    scene = build_scene(args, volume)
    job = sf.Job(scene.camera, scene.transfer_function, scene.width, scene.height, method=scene.method,
                 step=scene.step, shading=scene.shading, early_termination=scene.early_termination,
                 crop=scene.crop, crop_space=scene.crop_space)
    from .render import resolve_renderer
    result = sf.render_sort_first(comm, volume, [job], threads=args.threads, render_tile=args.tile,
                                  renderer=resolve_renderer(args.renderer) if comm.rank else "cpu",
                                  **({} if comm.size == 1 else dict(
                                      scheme=args.scheme, frames_in_flight=args.frames_in_flight, mode=args.mode,
                                      tile=args.subtask, alpha=args.alpha)))
    if comm.rank == 0:
        img = result[0]
        img.save(out, background=scene.background)
        if args.save_scene:
            scene.save(args.save_scene)
        if not args.quiet:
            print(f"{out}: {img.width}x{img.height} {scene.method} of {volume!r} on {comm.size} ranks "
                  f"(sort-first, {args.scheme}, {args.mode}) in {(time.perf_counter() - t0) * 1e3:.0f} ms")
    return 0


def render_parallel(args: argparse.Namespace, out: str) -> int:
    from .parallel.comm import guarded, run_threads, world
    body = _sort_last_rank if args.parallel == "sort-last" else _sort_first_rank
    comm = world()
    if comm.size == 1 and args.ranks > 1:
        run_threads(args.ranks, body, args, out)
        return 0
    return guarded(comm, body, comm, args, out)


def cmd_render(args: argparse.Namespace) -> int:
    out = _check_output(args.output, args)
    if args.parallel:
        return render_parallel(args, out)
    volume = load_volume(args)
    scene = build_scene(args, volume)
    bar = Progress("rendering", not args.quiet)
    from .render import gpu_info, resolve_renderer
    backend = "projection" if args.renderer == "projection" else resolve_renderer(args.renderer)
    if args.renderer == "auto" and not args.quiet:
        g = gpu_info()
        print(f"renderer: {'gpu: ' + g['name'] + ' (' + g['backend'] + ', ' + g['device_type'] + ')' if g else 'cpu'}")
    budget = None if args.gpu_budget is None else int(args.gpu_budget * 2**20)
    t0 = time.perf_counter()
    try:
        img = scene.render(volume, threads=args.threads, tile=args.tile, progress=bar, renderer=backend,
                           gpu_budget=budget, unit_distance=args.unit_distance)
    finally:
        bar.close()
    elapsed = time.perf_counter() - t0
    img.save(out, background=scene.background)
    if args.save_scene:
        scene.save(args.save_scene)
    if not args.quiet:
        st = img.stats
        rate = st["samples"] / st["seconds"] / 1e6 if st["seconds"] > 0 else float("nan")
        if "gpu" in st:
            print(f"GPU: {st['gpu']['gpu_seconds'] * 1e3:.1f} ms ({st['gpu']['timed_with']}), "
                  f"{st['gpu']['bricks']} brick(s) as {st['gpu']['format']}")
        if st.get("cycles"):
            print(f"visibility cycles: {st['cycles']} ({st['cycle_cells']} cells), drawn in per-pixel depth order")
        print(f"{out}: {img.width}x{img.height} {scene.method} of {volume!r} in "
              f"{elapsed * 1e3:.0f} ms (render {st['seconds'] * 1e3:.0f} ms, {st['samples'] / 1e6:.1f} M samples, "
              f"{rate:.0f} M samples/s)")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    import numpy as np
    from .mesh import Mesh, print_info
    volume = load_volume(args)
    if isinstance(volume, Mesh):
        return print_info(volume, args.json)
    lo, hi = volume.value_range
    src = volume.source
    info: dict[str, Any] = {
        "name": volume.name, "dims": list(volume.dims), "dtype": str(volume.dtype),
        "spacing": list(volume.spacing), "origin": list(volume.origin),
        "bounds": [list(b) for b in volume.bounds], "value_range": [lo, hi], "nan_voxels": volume.nan_count,
        "bytes": int(volume.array.nbytes), "format": getattr(src, "format", None),
        "time_steps": getattr(src, "n_steps", 1),
    }
    bins = 16
    if math.isfinite(lo) and math.isfinite(hi) and hi > lo:
        hist = volume.native().histogram(lo, hi, bins)
        info["histogram"] = {"bins": bins, "edges": np.linspace(lo, hi, bins + 1).tolist(),
                             "counts": hist.tolist()}
        total = int(hist.sum())
        cum = np.cumsum(hist)
        info["percentiles"] = {str(q): float(lo + (hi - lo) * (np.searchsorted(cum, q / 100 * total) + 0.5) / bins)
                               for q in (1, 50, 99)}
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"{volume.name or args.input}")
    print(f"  dims (x, y, z)   {volume.dims[0]} x {volume.dims[1]} x {volume.dims[2]}"
          f"  ({info['bytes'] / 2**20:.1f} MiB, {info['dtype']})")
    print(f"  spacing          {', '.join(f'{s:g}' for s in volume.spacing)}")
    print(f"  origin           {', '.join(f'{o:g}' for o in volume.origin)}")
    print(f"  value range      {lo:g} .. {hi:g}" + (f"  ({volume.nan_count} NaN voxels)" if volume.nan_count else ""))
    if info["time_steps"] != 1:
        print(f"  time steps       {info['time_steps']}")
    if "histogram" in info:
        counts = info["histogram"]["counts"]
        peak = max(counts) or 1
        print("  histogram")
        for i, c in enumerate(counts):
            a = info["histogram"]["edges"][i]
            print(f"    {a:>12.4g}  {'#' * max(0, round(40 * c / peak)):<40} {c}")
    return 0


def _write_json(path: str, payload: dict) -> None:
    with open(path, "w") as fh:
        json.dump(payload, fh, indent=2)
    print(f"wrote {path}")


def _write_text(path: str, text: str) -> None:
    with open(path, "w") as fh:
        fh.write(text)
    print(f"wrote {path}")


def _bench_sort_last(comm, args: argparse.Namespace) -> int:
    from .bench import print_sort_last_table, run_sort_last_bench
    rows = run_sort_last_bench(comm, args.strategies, args.sizes, args.reps, args.volume_size, args.threads)
    if rows is None:
        return 0
    print_sort_last_table(rows)
    if args.json:
        _write_json(args.json, {"kind": "sort-last", "rows": rows})
    if args.plot:
        from .telemetry import gantt_svg
        from .parallel.compositing import choose
        largest = max(r["width"] * r["height"] for r in rows)
        at_largest = [r for r in rows if r["width"] * r["height"] == largest]
        pick = choose(at_largest[0]["ranks"], largest)
        big = next((r for r in at_largest if r["strategy"] == pick), at_largest[0])
        size = (big["width"], big["height"])
        table = [["strategy", "N", "size", "frame ms", "composite ms"]] + [
            [r["strategy"], str(r["ranks"]), f"{r['width']}x{r['height']}", f"{r['frame_s'] * 1e3:.1f}",
             f"{r['composite_s'] * 1e3:.1f}"] for r in rows]
        _write_text(args.plot, gantt_svg(big["records"], f"sort-last {big['strategy']}, {big['ranks']} ranks, "
                                         f"{size[0]}x{size[1]}: one frame per rank", table))
    return 0


def _bench_sort_first(comm, args: argparse.Namespace, latency: float = 0.0) -> list | None:
    from .bench import run_sort_first_bench
    slow = None
    if args.slow:
        r, f = args.slow.split(":")
        slow = {int(r): float(f)}
    return run_sort_first_bench(comm, args.schemes, args.sizes[0], args.frames, args.volume_size, args.mode,
                                slow, args.threads)


def _bench_sort_first_local(args: argparse.Namespace) -> int:
    """The sort-first curves: every rank count of --ranks as in-process ranks."""
    from .parallel.comm import run_threads
    rows = []
    for n in [int(x) for x in args.ranks.split(",")]:
        if n == 1:
            from .parallel.comm import SelfComm
            rows += _bench_sort_first(SelfComm(), args) or []
        else:
            rows += run_threads(n, _bench_sort_first, args, latency=args.latency)[0] or []
    _finish_sort_first(args, rows)
    return 0


def _finish_sort_first(args: argparse.Namespace, rows: list) -> None:
    from .bench import print_sort_first_table, sort_first_curves
    print_sort_first_table(rows)
    if args.json:
        _write_json(args.json, {"kind": "sort-first", "rows": rows})
    if args.plot:
        _write_text(args.plot, sort_first_curves(rows))


def _bench_series(comm, args: argparse.Namespace) -> int:
    from .bench import print_series_table, run_series_bench, series_curves
    rows = run_series_bench(comm, args.frames, args.volume_size, args.sizes[0],
                            args.parallel if args.parallel else "sort-last", None, args.threads)
    if rows is None:
        return 0
    print_series_table(rows)
    if args.json:
        _write_json(args.json, {"kind": "series", "rows": rows})
    if args.plot:
        _write_text(args.plot, series_curves(rows))
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    if args.mesh:
        from .mesh import open_mesh
        from .mesh.bench import print_mesh_bench, run_mesh_bench
        rows = run_mesh_bench(open_mesh(args.mesh, field=args.field), args.threads or [1], args.sizes[0], args.reps,
                              args.method)
        print_mesh_bench(rows)
        if args.json:
            _write_json(args.json, {"kind": "mesh", "mesh": args.mesh, "rows": rows})
        return 0
    if args.threads is not None and len(args.threads) > 1:
        raise SceneError("a list of --threads is for --mesh; give one number")
    args.threads = args.threads[0] if args.threads else None
    if args.series:
        from .parallel.comm import guarded, run_threads, world
        comm = world()
        ranks = int(args.ranks.split(",")[0])
        if comm.size == 1 and ranks > 1:
            run_threads(ranks, _bench_series, args)
            return 0
        return guarded(comm, _bench_series, comm, args)
    if args.profile:
        from .bench import print_profile, run_profile
        rows = run_profile(args.sizes, args.threads, args.volume_size, args.reps)
        print_profile(rows)
        if args.json:
            with open(args.json, "w") as fh:
                json.dump({"kind": "profile", "rows": rows}, fh, indent=2)
        return 0
    if args.parallel == "sort-first":
        from .parallel.comm import guarded, run_threads, world
        comm = world()
        if comm.size == 1:
            return _bench_sort_first_local(args)
        rows = guarded(comm, _bench_sort_first, comm, args)
        if comm.rank == 0:
            _finish_sort_first(args, rows)
        return 0
    if args.parallel == "sort-last":
        from .parallel.comm import guarded, run_threads, world
        comm = world()
        ranks = int(args.ranks.split(",")[0])
        if comm.size == 1 and ranks > 1:
            run_threads(ranks, _bench_sort_last, args)
            return 0
        return guarded(comm, _bench_sort_last, comm, args)
    from .bench import run_bench, print_table
    records = run_bench(sizes=args.sizes, reps=args.reps, threads=args.threads, scenes=args.scenes,
                        volume_size=args.volume_size)
    print_table(records)
    if args.json:
        _write_json(args.json, {"records": records})
    return 0


def load_series(args: argparse.Namespace):
    from . import datasets
    from .io.series import ArraySeries, open_series
    if args.demo and args.input:
        raise SceneError("give either INPUT or --demo, not both")
    if args.demo:
        if args.demo not in ("time-varying", "blobs"):
            raise SceneError(f"animate needs a time series; the built-in one is --demo time-varying, not {args.demo!r}")
        n = args.demo_size or 64
        arr = datasets.time_varying_array(n, args.demo_steps)
        s = 2.0 / (n - 1)
        return ArraySeries(arr, (s, s, s), (-1.0, -1.0, -1.0), name=f"time-varying-{n}x{args.demo_steps}")
    if not args.input:
        raise SceneError("no input: give a 4D file, files of the steps (or a glob pattern), or --demo time-varying")
    options: dict[str, Any] = {}
    for key in ("dims", "dtype", "spacing", "origin", "byte_order"):
        v = getattr(args, key, None)
        if v is not None:
            options[key] = v
    if args.dataset:
        options["dataset"] = args.dataset
    inputs = args.input if len(args.input) > 1 else args.input[0]
    return open_series(inputs, format=args.format, **options)


class _SeriesDomain:
    def __init__(self, series) -> None:
        lo = tuple(series.origin)
        hi = tuple(o + (n - 1) * s for o, n, s in zip(series.origin, series.dims, series.spacing))
        self.bounds = (lo, hi)
        self.center = tuple(0.5 * (a + b) for a, b in zip(lo, hi))
        self.diagonal = math.dist(lo, hi)
        self.value_range = series.value_range()
        self.series = series

    def __repr__(self) -> str:
        return repr(self.series)


def _animate_rank(comm, args: argparse.Namespace) -> int:
    from .parallel import timeseries as ts
    series = load_series(args)
    domain = _SeriesDomain(series)
    scene = build_scene(args, domain)
    steps = list(range(series.n_steps))
    if args.steps:
        a, _, b = args.steps.partition(":")
        steps = steps[int(a or 0):int(b) if b else None]
    if not steps:
        raise SceneError(f"--steps {args.steps!r} selects no step of the {series.n_steps} there are")
    cam0 = scene.camera
    camera = (lambda t: cam0.orbit(args.orbit * (steps.index(t) / len(steps)), 0.0)) if args.orbit else cam0
    opts = dict(method=scene.method, step=scene.step, shading=scene.shading,
                early_termination=scene.early_termination, crop=scene.crop, crop_space=scene.crop_space)
    out = args.output
    video = out.lower().endswith((".mp4", ".mkv", ".mov", ".webm"))
    write, close = None, None
    bar = Progress("animating", not args.quiet and comm.rank == 0)
    if comm.rank == 0:
        if video:
            write, close = _video_writer(out, scene.width, scene.height, args.fps)
        else:
            write = ts.frames_writer(out)
        count = [0]
        t_begin = time.perf_counter()

        def write_and_report(t, data, inner=write):
            inner(t, data)
            count[0] += 1
            if bar.enabled:
                el = time.perf_counter() - t_begin
                rate = count[0] / el if el > 0 else 0.0
                left = (len(steps) - count[0]) / rate if rate > 0 else float("nan")
                sys.stderr.write(f"\ranimating [{'#' * int(30 * count[0] / len(steps)):<30}] {count[0]}/{len(steps)} "
                                 f"steps, {rate:.1f} steps/s, {left:.0f} s left")
                sys.stderr.flush()
        write = write_and_report
    groups = args.groups
    probe = None
    if groups == "auto":
        probe = ts.choose_groups(comm, series, camera, scene.transfer_function, scene.width, scene.height,
                                 parallel=args.parallel or "sort-last", **opts)
        groups = probe["choice"]
        if comm.rank == 0 and not args.quiet:
            best = next(c for c in probe["candidates"] if c["groups"] == groups)
            print(f"--groups auto: L = {groups} (probe: one step read in {probe['probe_read_step'] * 1e3:.0f} ms, "
                  f"rendered in {probe['probe_render_one_rank'] * 1e3:.0f} ms by one rank and "
                  f"{probe['probe_render_all_ranks'] * 1e3:.0f} ms by {comm.size}; predicted overall "
                  f"{best['predicted_overall']:.2f} s, start-up {best['predicted_startup']:.2f} s, "
                  f"inter-frame {best['predicted_delay'] * 1e3:.0f} ms)")
    result = ts.render_series(comm, series, camera, scene.transfer_function, scene.width, scene.height,
                              groups=int(groups), parallel=args.parallel or "sort-last", steps=steps,
                              budget=int(args.budget * 2**20), write=write,
                              frame_format="rgb" if video else "png", background=scene.background,
                              threads=args.threads, **opts)
    if comm.rank == 0:
        if close is not None:
            close()
        if bar.enabled:
            sys.stderr.write("\n")
        if not args.quiet:
            sm = result.summary()
            if probe is not None:
                best = next(c for c in probe["candidates"] if c["groups"] == int(groups))
                print(f"predicted overall {best['predicted_overall']:.2f} s, start-up {best['predicted_startup']:.2f} s; "
                      f"measured overall {sm['overall']:.2f} s, start-up {sm['startup_latency']:.2f} s")
            print(f"{out}: {sm['frames']} frames with {comm.size} ranks in {sm['groups']} group(s): overall "
                  f"{sm['overall']:.2f} s, start-up latency {sm['startup_latency']:.2f} s, inter-frame delay "
                  f"mean {sm['mean_delay'] * 1e3:.0f} ms, worst {sm['worst_delay'] * 1e3:.0f} ms")
        if args.json:
            with open(args.json, "w") as fh:
                json.dump({"summary": result.summary(), "probe": probe, "records": result.records,
                           "budget_peak": result.budget_peak}, fh, indent=2)
    return 0


def _video_writer(path: str, width: int, height: int, fps: float):
    try:
        import imageio_ffmpeg
    except ImportError:
        raise SceneError(f"{path}: writing video needs imageio-ffmpeg (pip install imageio-ffmpeg); "
                         "or give a folder for a PNG sequence") from None
    import numpy as np
    gen = imageio_ffmpeg.write_frames(path, (width, height), fps=fps, macro_block_size=1)
    gen.send(None)

    def write(t: int, data: bytes) -> None:
        gen.send(np.frombuffer(data, np.uint8).reshape(height, width, 3))

    return write, gen.close


def cmd_animate(args: argparse.Namespace) -> int:
    from .parallel.comm import guarded, run_threads, world
    out = args.output
    if not out.lower().endswith((".mp4", ".mkv", ".mov", ".webm")):
        if os.path.exists(out) and not os.path.isdir(out):
            raise SceneError(f"{out}: exists and is not a folder; give a folder for the PNG frames or a video file")
        if os.path.isdir(out) and any(n.startswith("frame_") for n in os.listdir(out)) and not args.overwrite:
            raise SceneError(f"{out}: already holds frame_*.png files; pass --overwrite to replace them")
    elif os.path.exists(out) and not args.overwrite:
        raise SceneError(f"{out}: exists; pass --overwrite to replace it")
    comm = world()
    if comm.size == 1 and args.ranks > 1:
        run_threads(args.ranks, _animate_rank, args)
        return 0
    return guarded(comm, _animate_rank, comm, args)


def cmd_serve(args: argparse.Namespace) -> int:
    import asyncio
    from .server.app import Server, apply_render_args, initial_state, make_token, volume_info
    from .server.engine import LocalEngine
    from .parallel.comm import world
    comm = world()
    if comm.size > 1 or args.parallel:
        from .server.mpi import serve_parallel
        return serve_parallel(comm, args)
    if args.series or (args.demo in ("time-varying", "blobs")):
        series = load_series(args)
        domain = _SeriesDomain(series)
        engine = LocalEngine(series=series, threads=args.threads)
        vol0 = engine.volume_at(0)
        hist = vol0.native().histogram(*domain.value_range, 64)
        like = domain
        like.dims, like.spacing, like.origin, like.name = series.dims, series.spacing, series.origin, str(series.path)
    else:
        vol = load_volume(args)
        engine = LocalEngine(volume=vol, threads=args.threads)
        lo, hi = vol.value_range
        hist = vol.native().histogram(lo, hi if hi > lo else lo + 1, 64)
        like = vol
    state = initial_state(like, args.size)
    apply_render_args(state, args)
    token = None if args.no_token else make_token()
    server = Server(engine, state, volume_info(like, hist), host=args.host, port=args.port, token=token)
    if args.host not in ("127.0.0.1", "localhost", "::1") and token is None:
        print("diaphane: warning: serving without a token on a public address", file=sys.stderr)
    try:
        asyncio.run(server.run(announce=lambda m: print(m, flush=True)))
    except OSError as exc:
        raise SceneError(f"cannot serve on {args.host}:{args.port}: {exc.strerror or exc}") from None
    return 0


COMMANDS: dict[str, tuple[Callable[[argparse.Namespace], int], str]] = {
    "render": (cmd_render, "render a volume to a PNG image"),
    "info": (cmd_info, "describe a volume: dims, dtype, spacing, value range, histogram"),
    "bench": (cmd_bench, "time standard scenes (frame time, samples per second)"),
    "animate": (cmd_animate, "render every time step of a series to a PNG sequence or a video"),
    "serve": (cmd_serve, "serve a volume to the browser viewer (prints the URL to open)"),
}


def make_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="diaphane", description="Parallel and distributed direct volume rendering.")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    r = sub.add_parser("render", help=COMMANDS["render"][1], description=COMMANDS["render"][1])
    add_input_options(r)
    r.add_argument("-o", "--output", required=True, help="output PNG file")
    r.add_argument("-q", "--quiet", action="store_true", help="print nothing on success")
    add_render_options(r)
    i = sub.add_parser("info", help=COMMANDS["info"][1], description=COMMANDS["info"][1])
    add_input_options(i)
    i.add_argument("--json", action="store_true", help="machine-readable output")
    a = sub.add_parser("animate", help=COMMANDS["animate"][1], description=COMMANDS["animate"][1])
    add_input_options(a, series=True)
    a.add_argument("-o", "--output", required=True, help="folder for frame_00000.png, ... or a video file (.mp4)")
    a.add_argument("-q", "--quiet", action="store_true")
    a.add_argument("--groups", default="1", help="processor groups L (1..N) or auto")
    a.add_argument("--orbit", type=float, default=0.0, metavar="DEGREES", help="turn the camera over the series")
    a.add_argument("--steps", default=None, metavar="A:B", help="a range of time steps")
    a.add_argument("--budget", type=float, default=1024.0, metavar="MiB", help="prefetch memory per rank")
    a.add_argument("--fps", type=float, default=24.0, help="video frame rate")
    a.add_argument("--demo-steps", type=_positive_int, default=16, help="steps of --demo time-varying")
    a.add_argument("--overwrite", action="store_true", help="replace existing frames or video")
    a.add_argument("--json", metavar="FILE", help="write the metrics and per-step records")
    add_render_options(a)
    v = sub.add_parser("serve", help=COMMANDS["serve"][1], description=COMMANDS["serve"][1])
    add_input_options(v, series=True)
    v.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    v.add_argument("--port", type=int, default=8765, help="port (0: any free port)")
    v.add_argument("--no-token", action="store_true", help="do not require the access token (trusted networks only)")
    v.add_argument("--series", action="store_true", help="INPUT is a time series (several files, a glob, 4D)")
    v.add_argument("--demo-steps", type=_positive_int, default=16, help="steps of --demo time-varying")
    v.add_argument("-q", "--quiet", action="store_true")
    add_render_options(v)
    b = sub.add_parser("bench", help=COMMANDS["bench"][1], description=COMMANDS["bench"][1])
    b.add_argument("--sizes", type=lambda s: [_size(x) for x in s.split(",")], default=[(512, 512)],
                   help="image sizes, e.g. 512x512,1024x1024")
    b.add_argument("--reps", type=_positive_int, default=5, help="timed renders per scene")
    b.add_argument("--threads", type=lambda t: [_positive_int(x) for x in t.split(",")], default=None,
                   help="render threads (with --mesh: a list, e.g. 1,2,4, for the speedup)")
    b.add_argument("--mesh", metavar="FILE", help="cell projection of this mesh against --threads")
    b.add_argument("--field", metavar="NAME", help="--mesh: the field to render")
    b.add_argument("--method", default="composite", help="--mesh: render method")
    b.add_argument("--scenes", default=None, help="comma-separated scene names (default: all)")
    b.add_argument("--volume-size", type=_positive_int, default=256, help="Marschner-Lobb size")
    b.add_argument("--json", metavar="FILE", help="write the records as JSON")
    b.add_argument("--parallel", choices=("sort-last", "sort-first"), default=None,
                   help="benchmark sort-last compositing or sort-first schemes (under mpiexec, or with --ranks)")
    b.add_argument("--series", action="store_true",
                   help="time series: overall time, start-up latency and inter-frame delay against the groups L "
                        "(--frames steps; with --parallel the strategy inside a group)")
    b.add_argument("--profile", action="store_true",
                   help="execution profile of the render workers for each task shape (tile, scanline, pixel)")
    b.add_argument("--frames", type=_positive_int, default=24, help="sort-first: frames of the orbit")
    b.add_argument("--schemes", default=None, help="sort-first: comma-separated schemes (default: all)")
    b.add_argument("--mode", choices=("strips", "tiles"), default="strips", help="sort-first work division")
    b.add_argument("--slow", default=None, metavar="RANK:FACTOR", help="sort-first: slow one worker down")
    b.add_argument("--latency", type=float, default=0.0, help="sort-first with --ranks: seconds per message")
    b.add_argument("--strategies", default=None, help="comma-separated compositing strategies (default: all)")
    b.add_argument("--ranks", default="1",
                   help="without mpiexec: in-process ranks (sort-first: a list, e.g. 1,2,3,4, for the curves)")
    b.add_argument("--plot", metavar="FILE.svg", help="draw a per-rank timeline of a frame and the table (SVG)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = make_parser()
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 2
    func = COMMANDS[args.command][0]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            warnings.formatwarning = lambda m, c, f, l, line=None: f"diaphane: warning: {m}\n"
            return func(args)
    except KeyboardInterrupt:
        print("diaphane: interrupted", file=sys.stderr)
        return 130
    except (DiaphaneError, OSError, ValueError) as exc:
        if args.debug:
            raise
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"diaphane: error: {msg}", file=sys.stderr)
        return 2
    except ImportError as exc:
        if args.debug:
            raise
        print(f"diaphane: error: {exc} (an optional dependency is missing)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

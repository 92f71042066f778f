"""What the commands share: option groups, loading the input, building the
scene, and opening the driver the options ask for.  Nothing outside
:mod:`diaphane.cli` reads an argparse namespace: these functions turn one into
sources, :class:`~diaphane.Scene` values and drivers."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
from typing import Any, Callable

from ..errors import SceneError
from ..model.scene import RENDERERS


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


def _integer(minimum: int, what: str) -> Callable[[str], int]:
    """An argparse type: an integer of at least ``minimum``; ``what`` opens the error."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            v = minimum - 1
        if v < minimum:
            raise argparse.ArgumentTypeError(f"{what}, got {text!r}")
        return v
    return parse


_positive_int = _integer(1, "expected a positive integer")
_level = _integer(0, "level must be an integer >= 0 (0: full resolution)")


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _slow(text: str) -> dict[int, float]:
    try:
        rank, factor = text.split(":")
        r, f = int(rank), float(factor)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--slow must look like RANK:FACTOR (e.g. 2:3), got {text!r}")
    if r < 1 or not (math.isfinite(f) and f >= 1.0):
        raise argparse.ArgumentTypeError(f"--slow needs a worker rank >= 1 and a factor >= 1, got {text!r}")
    return {r: f}


def _strategy(text: str) -> str:
    from ..composite import NAMES
    if text.strip().lower() not in NAMES:
        raise argparse.ArgumentTypeError(f"unknown compositing strategy {text!r}; choose one of {', '.join(NAMES)}")
    return text.strip().lower()


def _wire_codec(text: str) -> str:
    from ..transport.wire import WIRE_CODECS
    if text.strip().lower() not in WIRE_CODECS:
        raise argparse.ArgumentTypeError(f"unknown wire codec {text!r}; choose one of {', '.join(WIRE_CODECS)}")
    return text.strip().lower()


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number in 0..65535, got {text!r}")
    if not 0 <= v < 65536:
        raise argparse.ArgumentTypeError(f"expected a port number in 0..65535, got {text!r}")
    return v


def _groups(text: str) -> str:
    if text.strip().lower() == "auto":
        return "auto"
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of groups >= 1 or auto, got {text!r}")
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a number of groups >= 1 or auto, got {text!r}")
    return str(v)


def _finite_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}")
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def join_negative_values(argv: list[str]) -> list[str]:
    """``--domain -1000,400`` as ``--domain=-1000,400``: argparse takes a
    value that starts with a minus and holds a comma for an option, so a CT
    window in Hounsfield units or a camera at negative coordinates would need
    the ``=`` form."""
    out: list[str] = []
    for tok in argv:
        if (out and out[-1].startswith("--") and "=" not in out[-1]
                and re.fullmatch(r"-(\d|\.\d)[\d.eE+-]*(,[-+]?[\d.eE+-]+)+", tok)):
            out[-1] = f"{out[-1]}={tok}"
        else:
            out.append(tok)
    return out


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
    p.add_argument("--level", type=_level, default=None, metavar="K",
                   help="level of a multiscale pyramid, 0 the full resolution (OME-Zarr, e.g. written by "
                        "`diaphane pyramid`: default the finest that fits the memory budget; a demo volume: 0)")
    p.add_argument("--channel", type=int, default=None, metavar="C", help="OME-Zarr, TIFF: the channel to read")
    p.add_argument("--dims", type=_ints(3, "dims"), metavar="X,Y,Z", help="raw: voxels per axis")
    p.add_argument("--dtype", help="raw: voxel type (uint8, uint16, int16, float32, ...)")
    p.add_argument("--byte-order", choices=("little", "big"), help="raw: byte order")
    p.add_argument("--spacing", type=_floats(3, "spacing"), metavar="SX,SY,SZ", help="override the voxel spacing")
    p.add_argument("--origin", type=_floats(3, "origin"), metavar="OX,OY,OZ", help="override the origin")
    p.add_argument("-t", "--time-step", type=int, default=None, metavar="T",
                   help="time step of a series (default 0, or the scene's)")
    p.add_argument("--field", metavar="NAME", help="mesh: the point or cell field to render (NAME:0 for a component)")


def add_render_options(p: argparse.ArgumentParser) -> None:
    """Render options shared by ``render`` and, later, ``animate`` and ``serve``."""
    g = p.add_argument_group("image and camera")
    g.add_argument("--size", type=_size, default=(512, 512), metavar="WxH", help="image size (default 512x512)")
    g.add_argument("--azimuth", type=_finite_float, default=None, help="degrees about the up axis (default 30)")
    g.add_argument("--elevation", type=_finite_float, default=None, help="degrees above the horizon (default 20)")
    g.add_argument("--zoom", type=_positive_float, default=1.0, help="magnification of the fitted view")
    g.add_argument("--fov", type=_finite_float, default=30.0, help="vertical field of view in degrees")
    g.add_argument("--orthographic", action="store_true", help="parallel projection")
    g.add_argument("--camera-position", type=_floats(3, "camera position"), metavar="X,Y,Z")
    g.add_argument("--focal-point", type=_floats(3, "focal point"), metavar="X,Y,Z")
    g.add_argument("--view-up", type=_floats(3, "view up"), metavar="X,Y,Z", default=(0.0, 0.0, 1.0))
    g = p.add_argument_group("transfer function")
    g.add_argument("--preset", default=None, metavar="NAME|FILE.json",
                   help="a modality preset (ct-bone, ct-soft-tissue, ct-lung, ct-angio, ct-skin, ct-mip, mr-default, "
                   "mr-brain, mr-angio, mr-mip), a transfer function or preset JSON file, or a colour map with "
                   "--opacity (grayscale, viridis, magma, inferno, plasma, cool-warm, bone, hot); default: chosen "
                   "from the data's histogram")
    g.add_argument("--channel-tf", action="append", default=None, metavar="C:SPEC",
                   help="several channels (an OME-Zarr image with a channel axis): channel C's transfer function, "
                        "a preset or colour map name, a JSON file, 'off' or 'default'; repeat per channel")
    g.add_argument("--labels", metavar="FILE",
                   help="a label volume on the same grid (a segmentation), drawn over the volume in a palette "
                        "(label 0 transparent)")
    g.add_argument("--modality", type=str.upper, choices=("CT", "MR", "OTHER"), default=None,
                   help="what the default transfer function assumes (default: from the file, or a CT heuristic)")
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
    g.add_argument("--jitter", action="store_true", default=None,
                   help="jitter each ray's samples by a per-pixel fraction of a step (no wood-grain rings)")
    g.add_argument("--preintegrated", action="store_true", default=None,
                   help="pre-integrated transfer function: the segments between samples, not the samples")
    g.add_argument("--early-termination", type=_early_termination, default=argparse.SUPPRESS, metavar="off|THRESHOLD",
                   help="stop rays at this opacity (default 0.99); off renders exactly")
    g.add_argument("--crop", type=_floats(6, "crop"), metavar="X0,X1,Y0,Y1,Z0,Z1", help="axis-aligned crop box")
    g.add_argument("--crop-space", choices=("world", "voxel"), default="world", help="units of --crop")
    g.add_argument("--clip", type=_floats(6, "clip plane"), action="append", default=None,
                   metavar="X,Y,Z,NX,NY,NZ", help="clip plane through X,Y,Z keeping the side its normal points "
                   "to (world units; repeatable, at most 6)")
    g.add_argument("--background", default=None, help="black, white, #rrggbb or R,G,B in [0, 1]")
    g.add_argument("--threads", type=_positive_int, default=None, help="render threads (default: all cores)")
    g.add_argument("--tile", type=_size, default=None, metavar="WxH",
                   help="task shape in pixels (default: chosen per view, long thin tiles along the "
                        "screen direction nearest in memory)")
    g.add_argument("--renderer", choices=RENDERERS, default="cpu",
                   help="backend: cpu, gpu (wgpu: Vulkan, Metal, DX12), gpu-slices (texture slicing, for "
                        "comparison), projection (cell projection of the voxel cells; meshes always use it) or "
                        "auto (a GPU when there is one)")
    g.add_argument("--unit-distance", type=_positive_float, default=None, metavar="U",
                   help="meshes: world length the opacity is given for (default: the median edge length)")
    g.add_argument("--gpu-device", default=None, metavar="auto|N",
                   help="GPU adapter: N, or auto (each rank by its local rank: one rank per GPU of a node)")
    g.add_argument("--gpu-budget", type=_positive_float, default=None, metavar="MiB", help="GPU memory for the volume")
    g.add_argument("--memory-budget", type=_positive_float, default=None, metavar="MiB",
                   help="render out of core: hold at most this much of the volume (per rank) in memory, reading "
                        "it brick by brick from chunked storage (Zarr, HDF5)")
    g = p.add_argument_group("parallel rendering (under mpiexec, or --ranks N in-process ranks)")
    g.add_argument("--parallel", choices=("sort-last", "sort-first"), default=None,
                   help="sort-last: every rank renders its brick, partial images are composited; "
                        "sort-first: every worker holds the volume, rank 0 hands out strips or tiles")
    g.add_argument("--composite", type=_strategy, default="auto", metavar="STRATEGY",
                   help="serial, direct-send, binary-swap, radix-k, tree or auto (default)")
    g.add_argument("--radix-k", type=_positive_int, default=None, metavar="K", help="radix-k group size bound")
    g.add_argument("--split", choices=("kd", "grid"), default="kd", help="brick decomposition (default kd)")
    add_balance_options(g)
    g.add_argument("--wire-codec", type=_wire_codec, default="none", metavar="CODEC",
                   help="sort-last: how partial images travel while compositing: none (float32), lz4 or zstd "
                        "(byte-shuffled float32, bit-exact), f16, f16+lz4, f16+zstd (float16 colour: lossy, "
                        "bounded; docs/transport.md)")
    g.add_argument("--ranks", type=_positive_int, default=1,
                   help="without mpiexec: run this many ranks as threads of one process")
    g.add_argument("--scheme", choices=("simple", "preassign", "pipelined"), default="pipelined",
                   help="sort-first assignment: simple, pre-assignment, or pipelined (frames in flight)")
    g.add_argument("--frames-in-flight", type=_positive_int, default=None, metavar="K",
                   help="frames rendered while earlier ones are still composited or assembled "
                        "(sort-first pipelined: default 2; sort-last: default 1)")
    g.add_argument("--mode", choices=("strips", "tiles"), default="strips", help="sort-first work division")
    g.add_argument("--subtask", type=_size, default=(64, 64), metavar="WxH", help="sort-first tile size")
    g.add_argument("--alpha", type=float, default=0.9, help="sort-first balancing: forgetting factor")
    g.add_argument("--slow", type=_slow, default=None, metavar="RANK:FACTOR",
                   help="experiments: sort-first worker RANK takes FACTOR times as long per subtask")
    g.add_argument("--telemetry", metavar="FILE.jsonl", help="one JSON line per frame and rank: stage seconds, "
                   "samples, bytes, and the mode's state (strip shares, brick, group)")


def add_balance_options(g) -> None:
    """Sort-last balancing (render, serve, animate, bench)."""
    g.add_argument("--balance", choices=("static", "dynamic"), default=None,
                   help="sort-last: move the kd planes toward equal cost per rank before every frame (dynamic: the "
                        "default for serve, animate and bench) or keep them (static: the default for render)")
    g.add_argument("--balance-cost", choices=("time", "samples"), default="time",
                   help="what dynamic balancing equalises: render seconds (default) or samples (deterministic)")


def add_series_options(p: argparse.ArgumentParser) -> None:
    """Time series across processor groups (``animate``, ``serve``)."""
    g = p.add_argument_group("time series")
    g.add_argument("--groups", type=_groups, default=None, metavar="L|auto",
                   help="processor groups rendering whole time steps (1..N, or auto); --parallel is the mode "
                        "inside a group")
    g.add_argument("--budget", type=_positive_float, default=1024.0, metavar="MiB",
                   help="memory per rank for time steps read ahead (default 1024)")
    g.add_argument("--demo-steps", type=_positive_int, default=16, help="steps of --demo time-varying")


# -- the input ------------------------------------------------------------------

SERIES_DEMOS = ("time-varying", "blobs")


def _reader_options(args: argparse.Namespace) -> dict:
    options: dict[str, Any] = {}
    for key in ("dims", "dtype", "spacing", "origin", "byte_order", "level", "channel"):
        v = getattr(args, key, None)
        if v is not None:
            options[key] = v
    if getattr(args, "dataset", None):
        options["dataset"] = args.dataset
    return options


def _inputs(args: argparse.Namespace) -> list[str]:
    if args.input is None:
        return []
    return list(args.input) if isinstance(args.input, list) else [args.input]


def load_input(args: argparse.Namespace) -> Any:
    """What the options name: a built-in volume (a :class:`~diaphane.Volume`, or a
    series for the time-varying demo), a file as a source (each mode reads what
    it needs: the whole of it, mapped, or one brick), or a series (a glob
    pattern, several files, a 4D file)."""
    from .. import datasets
    from ..io import open_source
    from ..io.series import ArraySeries, Series, open_series
    inputs = _inputs(args)
    if args.demo and inputs:
        raise SceneError("give either INPUT or --demo, not both")
    if args.demo:
        given = [f"--{k.replace('_', '-')}" for k in ("dims", "dtype", "spacing", "origin", "byte_order", "channel",
                                                     "format", "field", "dataset") if getattr(args, k, None) is not None]
        if given:
            raise SceneError(f"{', '.join(given)} describe{'s' if len(given) == 1 else ''} a volume file; "
                             f"the demo {args.demo} has its own")
        if args.demo in SERIES_DEMOS:
            n = args.demo_size or 64
            steps = getattr(args, "demo_steps", 16)
            arr = datasets.time_varying_array(n, steps)
            s = 2.0 / (n - 1)
            return ArraySeries(arr, (s, s, s), (-1.0, -1.0, -1.0), name=f"time-varying-{n}x{steps}")
        vol = datasets.demo(args.demo, args.demo_size)
        if getattr(args, "level", None):
            from ..io.pyramid import level_volume
            vol = level_volume(vol, args.level)
        if getattr(args, "channel_tf", None):
            raise SceneError(f"--channel-tf needs an image with a channel axis (OME-Zarr, TIFF); the demo "
                             f"{args.demo} has one channel")
        if getattr(args, "labels", None):
            return with_labels(vol, args.labels)
        return vol
    if not inputs:
        raise SceneError("no input: give a volume file or --demo NAME (e.g. --demo marschner-lobb)")
    from ..mesh import is_mesh_path, open_mesh
    from ..mesh.series import open_mesh_series
    if args.format == "mesh" or (args.format is None and is_mesh_path(inputs[0])):
        if len(inputs) > 1 or any(ch in inputs[0] for ch in "*?["):
            return open_mesh_series(inputs if len(inputs) > 1 else inputs[0], field=args.field)
        return open_mesh(inputs[0], field=args.field)
    options = _reader_options(args)
    if len(inputs) > 1 or any(ch in inputs[0] for ch in "*?["):
        return open_series(inputs if len(inputs) > 1 else inputs[0], format=args.format, **options)
    src = open_source(inputs[0], format=args.format, **options)
    if getattr(args, "channel_tf", None):
        return multichannel_of(src)
    if getattr(args, "labels", None):
        return with_labels(src, args.labels)
    if src.n_steps > 1:
        return Series([src], src.path)
    return src


def multichannel_of(src: Any):
    """Every channel of a source as a :class:`~diaphane.MultiChannel` in memory (step 0)."""
    from ..model.channels import MultiChannel
    if not hasattr(src, "read_channels"):
        raise SceneError(f"{src.path}: --channel-tf needs an image with a channel axis (OME-Zarr, TIFF); "
                         f"this is a {src.format} file")
    return MultiChannel.from_array(src.read_channels(), 0, src.spacing, src.origin, src.direction,
                                   name=os.path.basename(src.path.rstrip("/")))


def with_labels(src: Any, path: str):
    """The source's volume and the label volume in ``path`` as one :class:`~diaphane.MultiChannel`."""
    from ..io import open_volume
    from ..model.channels import Labels, MultiChannel
    vol = src.volume(0) if hasattr(src, "volume") else src
    lab = open_volume(path)
    if lab.dims != vol.dims:
        raise SceneError(f"{path}: the labels have dims {lab.dims}, the volume {vol.dims}; they must share its grid")
    return MultiChannel([vol, Labels(lab.array, None, vol.spacing, vol.origin, vol.direction, name=lab.name)])


def channel_transfer(args: argparse.Namespace, volume: Any):
    """The :class:`~diaphane.ChannelTransfer` that ``--channel-tf C:SPEC`` options describe."""
    from ..model.channels import ChannelTransfer
    from ..model.presets import PRESETS, load_transfer
    from ..model.transfer import TransferFunction
    tfs = [TransferFunction.default_for(c) for c in volume.channels]
    for item in args.channel_tf or []:
        c, sep, spec = item.partition(":")
        try:
            c = int(c)
        except ValueError:
            c = -1
        if not sep or not 0 <= c < len(tfs):
            raise SceneError(f"--channel-tf {item!r}: give C:SPEC with C in 0..{len(tfs) - 1}")
        ch = volume.channels[c]
        if spec == "off":
            tfs[c] = TransferFunction([(0, 0, 0, 0)], [(0, 0.0)], (0, 1))
        elif spec == "default":
            continue
        elif spec.lower() in PRESETS:
            tfs[c] = TransferFunction.preset(spec, ch, max_opacity=args.max_opacity)
        elif spec.lower().endswith(".json"):
            tfs[c] = load_transfer(spec, ch, args.max_opacity)[0]
        else:
            lo, hi = ch.value_range
            tfs[c] = TransferFunction.preset(spec, (lo, hi if hi > lo else lo + 1), args.opacity,
                                             0.15 if args.max_opacity is None else args.max_opacity)
    return ChannelTransfer(tfs)


def is_series(source: Any) -> bool:
    return getattr(source, "n_steps", 1) > 1 and (hasattr(source, "read_brick") or callable(
        getattr(source, "value_range", None)))



# -- the scene ------------------------------------------------------------------

def _camera(args: argparse.Namespace, domain, base):
    from ..model.camera import DEFAULT_AZIMUTH, DEFAULT_ELEVATION, Camera
    w, h = args.size
    camera = base
    if camera is None or args.azimuth is not None or args.elevation is not None or args.camera_position:
        if args.camera_position:
            focal = args.focal_point or domain.center
            if args.orthographic:
                camera = Camera(args.camera_position, focal, args.view_up, projection="orthographic",
                                view_height=domain.diagonal)
            else:
                camera = Camera(args.camera_position, focal, args.view_up, fov=args.fov)
        else:
            camera = Camera.fit(domain, azimuth=DEFAULT_AZIMUTH if args.azimuth is None else args.azimuth,
                                elevation=DEFAULT_ELEVATION if args.elevation is None else args.elevation,
                                fov=args.fov, projection="orthographic" if args.orthographic else "perspective",
                                aspect=w / h)
    if args.zoom != 1.0:
        camera = camera.zoom(args.zoom)
    return camera


def build_scene(args: argparse.Namespace, domain):
    """The :class:`~diaphane.Scene` the options describe: ``--scene FILE`` first,
    then every option given on the command line over it.  ``domain`` (the
    driver's: its value range is the whole volume's) gives the fitted camera
    and the transfer function's default domain."""
    from ..model.methods import method_info
    from ..model.presets import PRESETS, load_transfer
    from ..model.scene import Scene
    from ..model.transfer import TransferFunction
    w, h = args.size
    scene = Scene.load(args.scene) if args.scene else None
    camera = _camera(args, domain, scene.camera if scene is not None else None)
    tf = scene.transfer_function if scene is not None else None
    suggested = None
    modality = getattr(args, "modality", None)
    if modality is not None:
        domain = dataclasses.replace(domain, modality=None if modality == "OTHER" else modality)
    if args.preset and (args.preset.lower() in PRESETS or args.preset.lower().endswith(".json")):
        if args.preset.lower() in PRESETS:
            tf, suggested = TransferFunction.preset(args.preset, domain, max_opacity=args.max_opacity), \
                PRESETS[args.preset.lower()].method
        else:
            tf, suggested = load_transfer(args.preset, domain, args.max_opacity)
        if args.domain:
            tf = tf.rescaled(args.domain)
    elif tf is None or args.preset or args.domain or args.max_opacity is not None or args.opacity != "ramp":
        if args.preset or args.max_opacity is not None or args.opacity != "ramp":
            lo_hi = args.domain or TransferFunction.default_for_range(domain.value_range, domain.name).domain
            tf = TransferFunction.preset(args.preset or "grayscale", lo_hi, args.opacity,
                                         0.15 if args.max_opacity is None else args.max_opacity)
        elif args.domain:
            tf = TransferFunction.default(args.domain)
        else:
            tf = TransferFunction.default_for(domain)
    if suggested is not None and args.method is None:
        args.method = suggested
    if scene is None:
        scene = Scene(camera, tf, w, h)
    changes: dict[str, Any] = {"camera": camera, "transfer_function": tf}
    if scene.size != (w, h) and args.size != (512, 512):
        changes.update(width=w, height=h)
    if args.method is not None:
        changes["method"] = method_info(args.method)["name"]
    if args.step is not None:
        changes["step"] = args.step
    if args.shading:
        changes["shading"] = True
    for flag in ("jitter", "preintegrated"):
        if getattr(args, flag, None):
            changes[flag] = True
    if hasattr(args, "early_termination"):
        changes["early_termination"] = args.early_termination
    if args.crop is not None:
        c = args.crop
        changes.update(crop=((c[0], c[2], c[4]), (c[1], c[3], c[5])), crop_space=args.crop_space)
    if getattr(args, "clip", None):
        changes["clip_planes"] = [(c[:3], c[3:]) for c in args.clip]
    if args.background is not None:
        bg = args.background
        changes["background"] = _floats(3, "background")(bg) if "," in bg else bg
    if getattr(args, "time_step", None) is not None:
        changes["time_step"] = int(args.time_step)
    if args.renderer != "cpu":
        from ..render import resolve_renderer
        changes["renderer"] = resolve_renderer(args.renderer)
    if getattr(args, "unit_distance", None) is not None:
        changes["unit_distance"] = args.unit_distance
    return scene.replace(**changes)


# -- the driver ---------------------------------------------------------------------

def mode_of(args: argparse.Namespace, comm, source: Any) -> str:
    """The mode the options ask for: ``--groups`` over a series, ``--parallel``, or
    one process (several ranks without ``--parallel`` render sort-last)."""
    groups = getattr(args, "groups", None)
    if groups not in (None, "1") and is_series(source):
        return "groups"
    if groups not in (None, "1") and not is_series(source):
        raise SceneError("--groups renders a time series; give a 4D file, several files, a glob pattern, "
                         "or --demo time-varying")
    if args.parallel:
        return args.parallel
    return "sort-last" if comm.size > 1 else "single"


def driver_options(args: argparse.Namespace, comm, mode: str, telemetry: Any = None) -> dict:
    """The options of the mode's driver, from the command line."""
    from ..render import resolve_renderer
    budget = None if args.gpu_budget is None else int(args.gpu_budget * 2**20)
    from ..render.gpu_device import resolve_gpu_device
    common = dict(threads=args.threads, telemetry=telemetry, gpu_device=resolve_gpu_device(args.gpu_device, comm))
    backend = resolve_renderer(args.renderer) if args.renderer != "cpu" else None
    inner = args.parallel or "sort-last"
    kind = inner if mode == "groups" else mode
    opts: dict[str, Any] = {}
    if kind == "single":
        opts = dict(tile=args.tile, renderer=backend, gpu_budget=budget)
    elif kind == "sort-last":
        opts = dict(split=args.split, strategy=args.composite, renderer=backend, gpu_budget=budget,
                    options={"k": args.radix_k} if args.radix_k else None,
                    in_flight=args.frames_in_flight or 1,
                    balance=args.balance or ("static" if args.split != "kd" else getattr(args, "balance_default",
                                                                                        "dynamic")),
                    balance_cost=args.balance_cost, wire_codec=getattr(args, "wire_codec", None))
    elif kind == "sort-first":
        opts = dict(render_tile=args.tile, renderer=backend if comm.rank else None,
                    scheme=args.scheme, frames_in_flight=args.frames_in_flight or 2, division=args.mode,
                    tile=args.subtask, alpha=args.alpha, slow=getattr(args, "slow", None))
    if hasattr(args, "budget"):
        opts["budget"] = int(args.budget * 2**20)
    if getattr(args, "memory_budget", None) is not None:
        if kind not in ("single", "sort-last"):
            raise SceneError(f"--memory-budget renders single-process or sort-last, not {kind}")
        opts["memory_budget"] = int(args.memory_budget * 2**20)
    if mode == "groups":
        return dict(common, groups=int(args.groups), inner=inner, **opts)
    return dict(common, **opts)


def telemetry_writer(args: argparse.Namespace, comm):
    """The display rank's JSON-lines writer when ``--telemetry`` is given."""
    path = getattr(args, "telemetry", None)
    if not path or comm.rank != 0:
        return None
    from ..telemetry import JsonlWriter
    return JsonlWriter(path)


def open_for(args: argparse.Namespace, comm, source: Any, mode: str | None = None):
    """The driver the options describe, for this rank (every rank calls it)."""
    from ..drivers import open_driver
    mode = mode or mode_of(args, comm, source)
    if mode == "single" and comm.size > 1:
        raise SceneError(f"{comm.size} ranks need --parallel sort-last or sort-first")
    tel = telemetry_writer(args, comm)
    return open_driver(comm, source, mode, **driver_options(args, comm, mode, tel))


def run_ranks(args: argparse.Namespace, body: Callable[..., Any], *extra: Any) -> Any:
    """Run ``body(comm, args, *extra)`` on every rank: MPI's under ``mpiexec``, or
    ``--ranks N`` threads of this process, or this process alone.  A rank that
    fails ends the run with one line naming it."""
    from ..transport import guarded, run_threads, world
    comm = world()
    ranks = getattr(args, "ranks", 1)
    ranks = int(str(ranks).split(",")[0])
    if comm.size == 1 and ranks > 1:
        return run_threads(ranks, body, args, *extra)[0]
    return guarded(comm, body, comm, args, *extra)


# -- output -------------------------------------------------------------------------

def check_output(path: str, args: argparse.Namespace, suffix: str = ".png", what: str = "the image") -> str:
    """The absolute path of an output file, checked before any work: its
    suffix, that it is not one of the inputs, that its folder exists and that
    it is not a folder itself."""
    out = os.path.abspath(path)
    if not out.lower().endswith(suffix):
        kind = "output images are PNG" if suffix == ".png" else f"{what} is written as {suffix.lstrip('.').upper()}"
        raise SceneError(f"{path}: {kind}; give a path ending in {suffix}")
    for inp in _inputs(args):
        if os.path.exists(inp) and os.path.exists(out) and os.path.samefile(out, inp):
            raise SceneError(f"{path}: refusing to overwrite the input volume with {what}")
    if os.path.isdir(out):
        raise SceneError(f"{path}: is a folder, not a file")
    parent = os.path.dirname(out)
    if not os.path.isdir(parent):
        raise SceneError(f"{path}: folder {parent} does not exist")
    if os.path.exists(out) and not getattr(args, "overwrite", False) and not _is_ours(out, suffix):
        raise SceneError(f"{path}: exists and is not {'a PNG image' if suffix == '.png' else 'a JSON file'}; "
                         f"pass --overwrite to replace it")
    return out


def _is_ours(path: str, suffix: str) -> bool:
    """Whether an existing output file is of the kind the command writes (a
    PNG, a JSON object): replacing an earlier render is expected, replacing
    anything else is data loss."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
    except OSError:
        return False
    if suffix == ".png":
        return head == b"\x89PNG\r\n\x1a\n"
    return head.lstrip()[:1] == b"{" or not head


def write_json(path: str, payload: dict) -> None:
    with open(path, "w") as fh:
        json.dump(payload, fh, indent=2)
    print(f"wrote {path}")


def write_text(path: str, text: str) -> None:
    with open(path, "w") as fh:
        fh.write(text)
    print(f"wrote {path}")

"""The ``diaphane`` command line: ``render``, ``info``, ``bench``, ``animate``,
``serve`` and ``relay``, one module per command; every command that renders goes through
a driver (:mod:`diaphane.drivers`).

Errors a user can cause end the command with one line on stderr naming the
problem and exit status 2; no traceback (``--debug`` shows one).
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from typing import Callable, Sequence

from .. import __version__, doctor
from ..errors import DiaphaneError
from .animate import cmd_animate
from .bench import cmd_bench
from .info import cmd_info
from .relay import cmd_relay
from .pyramid import cmd_pyramid
from .render import cmd_render
from .serve import cmd_serve, max_size
from .simulate import cmd_simulate

COMMANDS: dict[str, tuple[Callable[[argparse.Namespace], int], str]] = {
    "render": (cmd_render, "render a volume to a PNG image"),
    "info": (cmd_info, "describe a volume: dims, dtype, spacing, value range, histogram"),
    "bench": (cmd_bench, "time standard scenes (frame time, samples per second)"),
    "animate": (cmd_animate, "render every time step of a series to a PNG sequence or a video"),
    "serve": (cmd_serve, "serve a volume to the browser viewer (prints the URL to open)"),
    "relay": (cmd_relay, "a display daemon: viewers attach to it, a rendering job connects out to it"),
    "doctor": (doctor.cmd_doctor, "report what this installation can do and how to install what is missing"),
    "simulate": (cmd_simulate, "simulate frames of every strategy on a cluster to thousands of ranks (SimGrid)"),
    "pyramid": (cmd_pyramid, "write a multiscale pyramid (OME-Zarr) of a volume, for --level and the viewer"),
}


def make_parser() -> argparse.ArgumentParser:
    from .options import (_Parser, _port, _positive_float, _positive_int, _size, add_balance_options, add_input_options,
                          add_render_options, add_series_options)
    from .relay import add_relay_parser
    p = _Parser(prog="diaphane", description="Parallel and distributed direct volume rendering.")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    p.add_argument("--version", action="version", version=f"diaphane {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    r = sub.add_parser("render", help=COMMANDS["render"][1], description=COMMANDS["render"][1])
    add_input_options(r)
    r.add_argument("-o", "--output", required=True, help="output PNG file (an earlier PNG there is replaced)")
    r.add_argument("-q", "--quiet", action="store_true", help="print nothing on success")
    r.add_argument("--overwrite", action="store_true",
                   help="replace the output (or --save-scene) file even when it is not an earlier image (scene)")
    add_render_options(r)
    i = sub.add_parser("info", help=COMMANDS["info"][1], description=COMMANDS["info"][1])
    add_input_options(i)
    i.add_argument("--json", action="store_true", help="machine-readable output")
    a = sub.add_parser("animate", help=COMMANDS["animate"][1], description=COMMANDS["animate"][1])
    add_input_options(a, series=True)
    a.add_argument("-o", "--output", required=True, help="folder for frame_00000.png, ... or a video file (.mp4)")
    a.add_argument("-q", "--quiet", action="store_true")
    a.add_argument("--orbit", type=float, default=0.0, metavar="DEGREES", help="turn the camera over the series")
    a.add_argument("--camera-path", default=None, metavar="PATH",
                   help="orbit, zoom-in, zoom-out, or a JSON file of cameras (one per frame)")
    a.add_argument("--steps", default=None, metavar="A:B",
                   help="a range of time steps (default: from the scene's time step to the end)")
    a.add_argument("--fps", type=_positive_float, default=24.0, help="video frame rate")
    a.add_argument("--overwrite", action="store_true", help="replace existing frames or video")
    a.add_argument("--json", metavar="FILE", help="write the metrics and per-step records")
    add_render_options(a)
    add_series_options(a)
    v = sub.add_parser("serve", help=COMMANDS["serve"][1], description=COMMANDS["serve"][1])
    add_input_options(v, series=True)
    v.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    v.add_argument("--port", type=_port, default=8765, help="port (0: any free port)")
    v.add_argument("--no-token", action="store_true", help="do not require the access token (trusted networks only)")
    v.add_argument("--max-size", type=max_size, default=2048, metavar="N",
                   help="longest side of a frame in pixels (default 2048): the viewer renders at its window's "
                        "size times the device pixel ratio, up to this")
    v.add_argument("--series", action="store_true",
                   help="accepted for older scripts: several files, a glob pattern or a 4D file are a series anyway")
    v.add_argument("-q", "--quiet", action="store_true")
    v.add_argument("--relay", metavar="HOST:PORT", help="serve no page here: connect out to a relay "
                   "(diaphane relay) that the viewers attach to")
    v.add_argument("--secret-file", metavar="FILE", help="the relay's job secret (the file diaphane relay "
                   "created); or set DIAPHANE_RELAY_SECRET")
    v.add_argument("--target-fps", type=_positive_float, default=None, metavar="F",
                   help="adaptive quality: choose codec, JPEG quality and moving resolution from the measured "
                        "link and encode times to hold F frames/s while moving (lossless when still)")
    add_render_options(v)
    add_series_options(v)
    add_relay_parser(sub)
    doctor.add_options(sub.add_parser("doctor", help=COMMANDS["doctor"][1], description=COMMANDS["doctor"][1]))
    from .pyramid import add_arguments as pyramid_arguments
    y = sub.add_parser("pyramid", help=COMMANDS["pyramid"][1], description=COMMANDS["pyramid"][1])
    add_input_options(y)
    pyramid_arguments(y)
    from .simulate import add_arguments as simulate_arguments
    m = sub.add_parser("simulate", help=COMMANDS["simulate"][1], description=COMMANDS["simulate"][1])
    simulate_arguments(m)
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
    b.add_argument("--transport", action="store_true",
                   help="codecs on a turning view and a time series, frame rate and latency through a throttled "
                        "relay, compositing with compressed wire pixels (docs/transport.md)")
    b.add_argument("--quick", action="store_true", help="--transport: fewer frames, one size, short drags")
    b.add_argument("--input", metavar="FILE", help="--transport: the volume to turn (default: a built-in CT phantom)")
    b.add_argument("--profile", action="store_true",
                   help="execution profile of the render workers for each task shape (tile, scanline, pixel)")
    b.add_argument("--frames", type=_positive_int, default=24, help="sort-first: frames of the orbit")
    b.add_argument("--schemes", default=None, help="sort-first: comma-separated schemes (default: all)")
    b.add_argument("--mode", choices=("strips", "tiles"), default="strips", help="sort-first work division")
    b.add_argument("--slow", default=None, metavar="RANK:FACTOR", help="sort-first: slow one worker down")
    b.add_argument("--latency", type=float, default=0.0, help="sort-first with --ranks: seconds per message")
    b.add_argument("--strategies", default=None, help="comma-separated compositing strategies (default: all)")
    b.add_argument("--probe-kernels", action="store_true",
                   help="sort-last: every rank also times the image kernels beside each row's frames, all at once "
                        "(the rows' \"kernels\", for the simulator's comparison with real runs)")
    b.add_argument("--ranks", default="1",
                   help="without mpiexec: in-process ranks (sort-first: a list, e.g. 1,2,3,4, for the curves)")
    b.add_argument("--plot", metavar="FILE.svg", help="draw a per-rank timeline of a frame and the table (SVG)")
    b.add_argument("--telemetry", metavar="FILE.jsonl", help="one JSON line per frame and rank")
    b.add_argument("--camera-path", default=None, metavar="PATH",
                   help="sort-last balancing experiments: zoom-in, zoom-out or orbit (with --balance, or both)")
    add_balance_options(b)
    b.add_argument("--calibrate", action="store_true",
                   help="measure the simulator's compute costs and MPI latency/bandwidth here and write them "
                        "(--json FILE, default the calibration `diaphane simulate` reads)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    from .options import join_negative_values
    parser = make_parser()
    args = parser.parse_args(join_negative_values(list(sys.argv[1:] if argv is None else argv)))
    if not args.command:
        parser.print_help()
        return 2
    func = COMMANDS[args.command][0]
    shown = warnings.formatwarning
    try:
        with warnings.catch_warnings():
            # every warning once per place, one line each; other packages'
            # deprecation notices are meant for their callers' developers, not
            # for someone running a command
            warnings.simplefilter("default")
            warnings.filterwarnings("ignore", category=DeprecationWarning)
            warnings.filterwarnings("ignore", category=PendingDeprecationWarning)
            warnings.filterwarnings("default", category=DeprecationWarning, module=r"diaphane(\.|$)")
            warnings.formatwarning = format_warning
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
    finally:
        warnings.formatwarning = shown  # catch_warnings does not restore it


def format_warning(message, category, filename, lineno, line=None) -> str:
    """One line per warning: diaphane's own as they are, another package's
    with that package's name in front (``diaphane: warning: tifffile: ...``)."""
    parts = os.path.normpath(str(filename)).split(os.sep)
    ours = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if os.path.abspath(str(filename)).startswith(ours + os.sep):
        return f"diaphane: warning: {message}\n"
    where = next((parts[i + 1] for i in range(len(parts) - 2, -1, -1)
                  if parts[i] in ("site-packages", "dist-packages")), None)
    where = where or os.path.splitext(parts[-1])[0] or "python"
    return f"diaphane: warning: {where}: {message}\n"


if __name__ == "__main__":
    sys.exit(main())

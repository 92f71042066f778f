"""``diaphane pyramid IN OUT.zarr``: write a multiscale (OME-Zarr) pyramid of a volume."""

from __future__ import annotations

import argparse
import os
import time

from ..errors import SceneError
from .options import _positive_int, load_input


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..io.pyramid import CODECS, REDUCTIONS
    p.add_argument("output", metavar="OUT.zarr", help="the Zarr store to write (a folder ending in .zarr)")
    p.add_argument("--levels", type=_positive_int, default=None,
                   help="number of levels, full resolution included (default: until the largest axis is <= 32)")
    p.add_argument("--reduce", choices=tuple(REDUCTIONS), default="mean",
                   help="2x2x2 reduction: " + "; ".join(f"{k}: {v}" for k, v in REDUCTIONS.items()))
    p.add_argument("--chunks", type=_positive_int, default=64, help="chunk side in voxels (default 64)")
    p.add_argument("--codec", choices=CODECS, default="zstd", help="chunk compression (default zstd)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT.zarr if it exists")
    p.add_argument("-q", "--quiet", action="store_true")


def cmd_pyramid(args: argparse.Namespace) -> int:
    from ..io.pyramid import write_pyramid
    out = os.path.abspath(args.output)
    if not out.lower().rstrip("/").endswith(".zarr"):
        raise SceneError(f"{args.output}: the pyramid is a Zarr store; give a path ending in .zarr")
    parent = os.path.dirname(out.rstrip("/"))
    if not os.path.isdir(parent):
        raise SceneError(f"{args.output}: folder {parent} does not exist")
    source = load_input(args)
    if getattr(args, "level", None):
        raise SceneError("--level selects a level to read; a pyramid is written from the full resolution")
    t0 = time.perf_counter()
    levels = write_pyramid(source, out, levels=args.levels, reduce=args.reduce, chunks=args.chunks,
                           codec=args.codec, overwrite=args.overwrite)
    if not args.quiet:
        from ..io.pyramid import level_dims
        for k, lv in enumerate(levels):
            dims = level_dims(source.dims, k)
            print(f"level {k}: {dims[0]}x{dims[1]}x{dims[2]} voxels, spacing "
                  f"{', '.join(f'{s:g}' for s in lv.spacing)}, origin {', '.join(f'{o:g}' for o in lv.origin)}")
        print(f"wrote {args.output} ({len(levels)} levels, {args.reduce}, {args.codec}) in "
              f"{time.perf_counter() - t0:.1f} s")
    return 0

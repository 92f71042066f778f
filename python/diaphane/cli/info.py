"""``diaphane info``: what a volume is (dims, dtype, spacing, value range, histogram)."""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

from .options import load_input


def cmd_info(args: argparse.Namespace) -> int:
    import numpy as np
    from ..mesh import Mesh, print_info
    from ..model.orientation import describe
    from ..model.volume import Volume
    source = load_input(args)
    if isinstance(source, Mesh):
        return print_info(source, args.json)
    volume = source if isinstance(source, Volume) else source.volume(int(args.time_step or 0))
    lo, hi = volume.value_range
    src = volume.source
    info: dict[str, Any] = {
        "name": volume.name, "dims": list(volume.dims), "dtype": str(volume.dtype),
        "spacing": list(volume.spacing), "origin": list(volume.origin),
        "direction": [list(r) for r in volume.direction], "orientation": describe(volume.direction),
        "modality": volume.modality,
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
    print(f"  orientation      {info['orientation']}")
    if volume.modality:
        print(f"  modality         {volume.modality}")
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

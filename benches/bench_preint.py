"""Pre-integration (DESIGN §6) against plain sampling: PSNR against a fine
reference (plain sampling at ``--ref-step`` voxels, early termination off: the
continuous model's limit) and frame time, on scene A of issue 15 (Marschner-Lobb
256^3, the issue's transfer function), on the bench scene's three narrow bands,
and on the InVesalius head CT of shared/DATA.md when it is installed.

Usage::

    .venv/bin/python benches/bench_preint.py --size 256 --reps 3 --threads 2

Every variant renders each view in turn (interleaved), the reported time is the
median; PSNR is over the 8-bit RGB image on black.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import bench_vtk  # noqa: E402
from bench_speed import SCENE_A, orbit_view  # noqa: E402

CT_PATH = "/usr/share/doc/invesalius-examples/examples/Cranium.inv3"
#: skin and bone of the head CT (HU)
CT_TF = {"colors": [(-1024, 0, 0, 0), (-200, 0.8, 0.5, 0.4), (300, 1, 0.9, 0.8), (2986, 1, 1, 1)],
         "opacities": [(-1024, 0), (-300, 0), (-100, 0.05), (100, 0.0), (250, 0), (600, 0.4), (2986, 0.8)]}

VARIANTS = (("plain 0.25", 0.25, False), ("plain 0.5", 0.5, False), ("plain 1.0", 1.0, False),
            ("pre 1.0", 1.0, True), ("pre 0.5", 0.5, True))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--ref-step", type=float, default=0.05)
    ap.add_argument("--azimuths", default="0,45", help="orbit azimuths of the Marschner-Lobb scenes")
    ap.add_argument("--early-termination", default="0.99",
                    help="of the variants (the reference has none): a threshold, or 'off'")
    args = ap.parse_args(argv)
    import diaphane

    ml = np.ascontiguousarray(np.asarray(diaphane.datasets.marschner_lobb(bench_vtk.N).array), np.float32)
    base = bench_vtk.make_scene(ml, "diaphane.datasets.marschner_lobb(256)")
    ml_vol = diaphane.Volume(ml, spacing=base.spacing, origin=base.origin)
    scenes = []
    for az in (float(a) for a in args.azimuths.split(",")):
        v = orbit_view(az)
        cam = diaphane.Camera(v.position, v.focal_point, v.view_up, fov=v.fov)
        scenes.append((f"A az{az:g}", ml_vol, cam, diaphane.TransferFunction(
            colors=list(SCENE_A["colors"]), opacities=list(SCENE_A["opacities"]))))
        scenes.append((f"bench az{az:g}", ml_vol, cam, diaphane.TransferFunction(
            colors=list(bench_vtk.COLORS), opacities=list(bench_vtk.opacity_points()))))
    if os.path.exists(CT_PATH):
        ct = diaphane.open_volume(CT_PATH)
        scenes.append(("head CT", ct, diaphane.Camera.fit(ct, 30, 20),
                       diaphane.TransferFunction(domain=(-1024, 2986), **CT_TF)))
    else:
        print(f"(no {CT_PATH}: apt-get install invesalius-examples for the real volume)")
    n, T = args.size, args.threads
    et = None if args.early_termination == "off" else float(args.early_termination)
    print(f"{n}x{n}, {T} threads, reference: plain at {args.ref_step} voxels, early termination off; "
          f"variants: early termination {args.early_termination}")
    print(f"{'scene':>12} " + " ".join(f"{name:>22}" for name, _, _ in VARIANTS))
    for label, vol, cam, tf in scenes:
        ref = diaphane.render(vol, cam, tf, n, n, step=args.ref_step, early_termination=None, threads=T)
        ref8 = ref.to_uint8((0, 0, 0))
        times = {name: [] for name, _, _ in VARIANTS}
        images = {}
        for _ in range(args.reps + 1):  # the first round warms up (tables, macrocells, bricked copy)
            for name, step, pre in VARIANTS:
                t0 = time.perf_counter()
                images[name] = diaphane.render(vol, cam, tf, n, n, step=step, preintegrated=pre, threads=T,
                                               early_termination=et)
                times[name].append(time.perf_counter() - t0)
        cells = []
        for name, _, _ in VARIANTS:
            p = bench_vtk.psnr(images[name].to_uint8((0, 0, 0)), ref8)
            cells.append(f"{p:6.2f} dB {bench_vtk.median(times[name][1:]) * 1e3:7.1f} ms")
        print(f"{label:>12} " + " ".join(f"{c:>22}" for c in cells), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

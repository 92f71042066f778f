"""CPU speed at equal quality (issue 15): diaphane against VTK's CPU ray caster
on an orbit of views, unshaded and shaded, interleaved in one process.

Scenes (both Marschner-Lobb 256^3 float32 on [-1, 1]^3, perspective 30 degrees,
focal point at the origin, up +z, 7 units away at 30 degrees elevation, samples
every half voxel, early termination at the defaults):

- ``A``: the issue's scene: colour (0, 0.23, 0.30, 0.75), (0.5, 0.87, 0.87, 0.87),
  (1, 0.71, 0.02, 0.15); opacity per voxel step (0, 0), (0.40, 0), (0.50, 0.20),
  (0.60, 0), (0.85, 0), (1.0, 0.05): a band around 0.5 and a faint slab at the
  bottom of the volume, so half the samples carry opacity.
- ``bench``: the scene of ``bench_vtk.py`` (three narrow opacity bands).

Each scene is rendered at every azimuth of the orbit (``--azimuths N``: N
views 360/N degrees apart) by both renderers, frame by frame in turn (the
order flips every pair), after one untimed warm-up frame each per view.  The
orbit time of a renderer is the sum over the views of its median frame time;
the headline ratio is diaphane's orbit time (wall time of ``diaphane.render``
from Python) over VTK's (its ray casting alone, ``cast``: the comparison least
favourable to diaphane).  Shaded runs use VTK's ``ShadeOn`` with its defaults
(ambient 0.1, diffuse 0.7, specular 0.2, power 10, the automatic headlight) and
the same coefficients for diaphane's Blinn-Phong headlight.

Quality, at the views of ``--quality-views`` (indices into the orbit): PSNR of
both 8-bit images against a fine reference of the same view (diaphane at
``--ref-step`` voxels with early termination off, and VTK at the same sample
distance), and the mean absolute difference between the two renderers' images;
the shaded difference is written as an image (``diff_x8_*.png``).

Usage::

    .venv/bin/python benches/bench_speed.py --scenes A,bench --sizes 512,1024 \\
        --azimuths 8 --reps 3 --threads 2 --shading off,on --out bench-results/speed
"""

from __future__ import annotations

import argparse
import datetime
import gc
import json
import math
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import bench_vtk  # noqa: E402  (scene helpers, PSNR, PNG writer)

#: VTK's shading defaults (vtkVolumeProperty), given to both renderers
VTK_SHADING = {"ambient": 0.1, "diffuse": 0.7, "specular": 0.2, "shininess": 10.0}

SCENE_A = {
    "colors": ((0.0, 0.23, 0.30, 0.75), (0.5, 0.87, 0.87, 0.87), (1.0, 0.71, 0.02, 0.15)),
    "opacities": ((0.0, 0.0), (0.40, 0.0), (0.50, 0.20), (0.60, 0.0), (0.85, 0.0), (1.0, 0.05)),
}


def scene_tf(name: str):
    if name == "A":
        return SCENE_A["colors"], SCENE_A["opacities"]
    if name == "bench":
        return bench_vtk.COLORS, bench_vtk.opacity_points()
    raise SystemExit(f"bench_speed: unknown scene {name!r} (A, bench)")


def orbit_view(azimuth_deg: float, elevation_deg: float = 30.0, distance: float = 7.0):
    from vtk_peer import View
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    pos = (distance * math.cos(e) * math.sin(a), -distance * math.cos(e) * math.cos(a), distance * math.sin(e))
    return View(position=pos, focal_point=(0.0, 0.0, 0.0), view_up=(0.0, 0.0, 1.0), fov=30.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", default="A,bench")
    ap.add_argument("--sizes", default="512,1024")
    ap.add_argument("--azimuths", type=int, default=8, help="views on the orbit")
    ap.add_argument("--reps", type=int, default=3, help="timed frames per renderer per view")
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--shading", default="off,on", help="off, on or both (comma-separated)")
    ap.add_argument("--quality-views", default="0", help="orbit indices scored against fine references")
    ap.add_argument("--ref-step", type=float, default=0.05, help="reference step in voxels")
    ap.add_argument("--out", default="bench-results/speed")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",") if s]
    shadings = [{"off": False, "on": True}[s.strip()] for s in args.shading.split(",") if s.strip()]
    quality_views = {int(i) for i in args.quality_views.split(",") if i.strip()}
    T = int(args.threads)
    os.makedirs(args.out, exist_ok=True)

    import vtk_peer

    import diaphane

    volume = np.ascontiguousarray(np.asarray(diaphane.datasets.marschner_lobb(bench_vtk.N).array), np.float32)
    base = bench_vtk.make_scene(volume, "diaphane.datasets.marschner_lobb(256)")
    d_vol = diaphane.Volume(volume, spacing=base.spacing, origin=base.origin)
    step = base.step_voxels
    views = [orbit_view(360.0 * i / args.azimuths) for i in range(args.azimuths)]
    record = {"benchmark": "bench_speed", "command": " ".join([os.path.basename(sys.executable)] + sys.argv),
              "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "machine": {"cpu": bench_vtk.cpu_model(), "cores": os.cpu_count()},
              "versions": {"vtk": vtk_peer.VTK_VERSION, "diaphane": getattr(diaphane, "__version__", "?")},
              "threads": T, "reps": args.reps, "azimuths": [360.0 * i / args.azimuths for i in range(args.azimuths)],
              "step_voxels": step, "ref_step_voxels": args.ref_step, "vtk_shading": VTK_SHADING, "runs": []}
    rows = []
    for scene_name in [s.strip() for s in args.scenes.split(",") if s.strip()]:
        colors, opacities = scene_tf(scene_name)
        tf = diaphane.TransferFunction(colors=list(colors), opacities=list(opacities))
        for shade in shadings:
            vs = vtk_peer.VtkScene(volume, base.spacing, base.origin, colors, opacities, T, shade=shade)
            shading = VTK_SHADING if shade else False

            def d_render(view, size, st, et):
                cam = diaphane.Camera(view.position, view.focal_point, view.view_up, fov=view.fov)
                t0 = time.perf_counter()
                img = diaphane.render(d_vol, cam, tf, size, size, step=st, shading=shading,
                                      early_termination=et, threads=T)
                return img, time.perf_counter() - t0

            for size in sizes:
                per_view = []
                for vi, view in enumerate(views):
                    vs.set_view(view, size, size, step * base.unit)
                    d_render(view, size, step, 0.99)
                    vs.frame()
                    d_t, v_t = [], []
                    gc.collect()
                    gc.disable()
                    try:
                        for i in range(args.reps):
                            for who in (("d", "v") if i % 2 == 0 else ("v", "d")):
                                if who == "d":
                                    img, wall = d_render(view, size, step, 0.99)
                                    d_t.append(wall)
                                else:
                                    v_t.append(vs.frame())
                    finally:
                        gc.enable()
                    entry = {"azimuth": 360.0 * vi / args.azimuths, "diaphane_s": d_t,
                             "vtk_cast_s": [t["cast"] for t in v_t], "vtk_draw_s": [t["draw"] for t in v_t],
                             "samples": int(img.stats["samples"])}
                    if vi in quality_views:
                        tag = f"{scene_name}_{'shaded' if shade else 'plain'}_{size}_az{int(entry['azimuth'])}"
                        d_img = img.to_uint8(background=(0, 0, 0))
                        v_img = vs.image("raycast")
                        ref_d = d_render(view, size, args.ref_step, None)[0].to_uint8(background=(0, 0, 0))
                        vs.set_view(view, size, size, args.ref_step * base.unit)
                        vs.frame()
                        ref_v = vs.image("raycast")
                        entry["quality"] = {
                            "psnr_diaphane_vs_ref_diaphane": bench_vtk.psnr(d_img, ref_d),
                            "psnr_vtk_vs_ref_diaphane": bench_vtk.psnr(v_img, ref_d),
                            "psnr_diaphane_vs_ref_vtk": bench_vtk.psnr(d_img, ref_v),
                            "psnr_vtk_vs_ref_vtk": bench_vtk.psnr(v_img, ref_v),
                            "mad_diaphane_vs_vtk": bench_vtk.mad(d_img, v_img),
                            "mad_ref_diaphane_vs_ref_vtk": bench_vtk.mad(ref_d, ref_v),
                        }
                        for name, im in (("diaphane", d_img), ("vtk", v_img), ("ref_diaphane", ref_d),
                                         ("ref_vtk", ref_v)):
                            bench_vtk.save_png(os.path.join(args.out, f"{name}_{tag}.png"), im)
                        bench_vtk.save_png(os.path.join(args.out, f"diff_x8_{tag}.png"),
                                           bench_vtk.diff_image(d_img, v_img))
                    per_view.append(entry)
                d_orbit = sum(bench_vtk.median(e["diaphane_s"]) for e in per_view)
                v_orbit = sum(bench_vtk.median(e["vtk_cast_s"]) for e in per_view)
                run = {"scene": scene_name, "shading": shade, "size": size, "views": per_view,
                       "diaphane_orbit_s": d_orbit, "vtk_cast_orbit_s": v_orbit, "ratio": d_orbit / v_orbit,
                       "ratio_per_view": [bench_vtk.median(e["diaphane_s"]) / bench_vtk.median(e["vtk_cast_s"])
                                          for e in per_view]}
                record["runs"].append(run)
                rows.append(run)
                print(f"{scene_name:>5} {'shaded' if shade else 'plain':>6} {size:>5}^2  diaphane "
                      f"{d_orbit * 1e3:8.1f} ms  VTK cast {v_orbit * 1e3:8.1f} ms  ratio {run['ratio']:.3f}  "
                      f"per view {' '.join(f'{r:.2f}' for r in run['ratio_per_view'])}", flush=True)
                for e in per_view:
                    if "quality" in e:
                        q = e["quality"]
                        print(f"        az {e['azimuth']:5.1f}: PSNR d/refD {q['psnr_diaphane_vs_ref_diaphane']:.2f} "
                              f"v/refD {q['psnr_vtk_vs_ref_diaphane']:.2f} d/refV {q['psnr_diaphane_vs_ref_vtk']:.2f} "
                              f"v/refV {q['psnr_vtk_vs_ref_vtk']:.2f}  MAD d-v {q['mad_diaphane_vs_vtk']:.3f}",
                              flush=True)
    with open(os.path.join(args.out, "bench_speed.json"), "w") as f:
        json.dump(record, f, indent=2)
    print(f"wrote {os.path.join(args.out, 'bench_speed.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""diaphane's cell projection against ParaView's unstructured volume rendering.

One mesh, one transfer function, one camera for everyone:

- the mesh: a unit box with a cylindrical hole through it, meshed to
  tetrahedra by Gmsh (``--size`` sets the element size; without gmsh a
  hexahedral block with a tunnel, split into tetrahedra), with the smooth
  point field ``p`` of tests/test_mesh.py, written to one ``.vtu``;
- the transfer function: three colour points and four opacity points in data
  units, opacity per ``unit_distance`` (ParaView's ScalarOpacityUnitDistance);
- a perspective camera (view angle 30 degrees, azimuth 30, elevation 20), or
  with ``--orbit N`` N of them around the mesh (azimuth 30 + 360 k / N): the
  frames cycle through the views, each diaphane frame on the same view as the
  mapper's frame beside it, and agreement is measured over all the views.

ParaView (``pvbatch`` under Xvfb, its own Python, kept running as a server)
renders with each of its
unstructured mappers: ``Projected tetra`` (OpenGL; on this machine Mesa's
llvmpipe), ``Z sweep`` and ``Bunyk ray cast`` (CPU), and ``Resample To Image``
(resampled to a grid, ParaView's default size, and ray cast).  diaphane renders the same
``.vtu`` read through meshio.  Timings alternate frame by frame: after a
warm-up of each, one diaphane frame, one frame of the mapper, and so on,
``--rounds`` × ``--reps`` of each, mapper after mapper; medians are reported,
and a mapper's ratio is its median over the median of the diaphane frames
interleaved with it (this machine's speed drifts by tens of per cent within
a minute, so frames taken in separate blocks do not compare).  ParaView's frame time is ``Render()``: its mapper's work plus
drawing the image, up to ``WaitForCompletion()`` (OpenGL may return before
llvmpipe has drawn it; its framebuffer is read only once, after the timing).

Agreement: every renderer draws the view again at ``--check`` pixels, compared
(RGB over black, 0..1) with the independent numpy ray–tetrahedron integrator
of tests/mesh_reference.py: mean and 99th percentile of the absolute error,
over all pixels and channels.

Usage::

    .venv/bin/python benches/bench_mesh.py --size 0.05 --pixels 512 --check 96 --threads 2
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

import diaphane  # noqa: E402
import mesh_reference as ref  # noqa: E402
from test_mesh import field, holed_block  # noqa: E402

MAPPERS = ("Projected tetra", "Z sweep", "Bunyk ray cast", "Resample To Image")

GEO = """SetFactory("OpenCASCADE");
Box(1) = {{0, 0, 0, 1, 1, 1}};
Cylinder(2) = {{0.5, -0.1, 0.5, 0, 1.2, 0, 0.22}};
BooleanDifference(3) = {{ Volume{{1}}; Delete; }}{{ Volume{{2}}; Delete; }};
Mesh.CharacteristicLengthMax = {h};
Mesh.CharacteristicLengthMin = {h};
"""

PV_SCRIPT = r'''
import json, sys, time
import numpy as np
from paraview.simple import *
import vtk
from vtkmodules.util.numpy_support import vtk_to_numpy
cfg = json.load(open(sys.argv[1]))
r = XMLUnstructuredGridReader(FileName=[cfg["file"]])
v = CreateView("RenderView")
v.OrientationAxesVisibility = 0
try:
    v.UseColorPaletteForBackground = 0
except AttributeError:
    pass
v.Background = [0.0, 0.0, 0.0]
d = Show(r, v)
d.SetRepresentationType("Volume")
ColorBy(d, ("POINTS", "p"))
lut = GetColorTransferFunction("p")
lut.AutomaticRescaleRangeMode = "Never"
lut.ColorSpace = "RGB"
lut.RGBPoints = [x for p in cfg["colors"] for x in p]
pwf = GetOpacityTransferFunction("p")
pwf.Points = [x for p in cfg["opacities"] for x in (p[0], p[1], 0.5, 0.0)]
d.ScalarOpacityFunction = pwf
d.ScalarOpacityUnitDistance = cfg["unit_distance"]
cams = cfg["cameras"]

def frame(w, h, nudge=0.0, k=0):
    cam = cams[k]
    v.ViewSize = [w, h]
    v.CameraPosition = [c + nudge for c in cam["position"]]
    v.CameraFocalPoint = cam["focal_point"]
    v.CameraViewUp = cam["view_up"]
    v.CameraViewAngle = cam["fov"]
    v.CameraParallelProjection = 0
    Render(v)
    # OpenGL may return before the image is drawn (llvmpipe's threads go
    # on rasterising): wait for it, so the frame is timed whole and its tail
    # does not run into the next diaphane frame
    v.GetRenderWindow().WaitForCompletion()

def grab(w, h):
    w2i = vtk.vtkWindowToImageFilter()
    w2i.SetInput(v.GetRenderWindow())
    w2i.ReadFrontBufferOff()
    w2i.Update()
    a = vtk_to_numpy(w2i.GetOutput().GetPointData().GetScalars()).reshape(h, w, -1)[::-1, :, :3]
    return np.ascontiguousarray(a)

# a server: one command per line from the pipe sys.argv[2] (pvbatch gives the
# script no stdin), one answer per line ("@@ ...") on stdout, so that the caller
# can alternate single frames with diaphane's
i = 0
print("@@ ready", flush=True)
for line in open(sys.argv[2]):
    cmd, _, arg = line.strip().partition(" ")
    w, h = cfg["pixels"]
    if cmd == "select":
        d.SelectMapper = arg
        frame(w, h)
        print("@@ ok", flush=True)
    elif cmd == "frame":
        i += 1
        t0 = time.perf_counter()
        frame(w, h, nudge=1e-7 * ((i % 2) * 2 - 1), k=int(arg))
        print(f"@@ {time.perf_counter() - t0}", flush=True)
    elif cmd == "check":
        k, _, name = arg.partition(" ")
        cw, ch = cfg["check"]
        frame(cw, ch, k=int(k))
        np.save(cfg["out"] + "/" + name.replace(" ", "_") + f"_{k}.npy", grab(cw, ch))
        print("@@ ok", flush=True)
    else:
        break
'''


def make_mesh(folder: str, h: float) -> str:
    """The benchmark mesh as a .vtu with point field p; returns its path."""
    import meshio
    path = os.path.join(folder, "bench.vtu")
    if shutil.which("gmsh"):
        geo = os.path.join(folder, "bench.geo")
        with open(geo, "w") as fh:
            fh.write(GEO.format(h=h))
        msh = os.path.join(folder, "bench.msh")
        subprocess.run(["gmsh", "-3", geo, "-o", msh, "-format", "msh22"], check=True, capture_output=True)
        m = meshio.read(msh)
        tets = np.concatenate([b.data for b in m.cells if b.type == "tetra"])
        pts = m.points
    else:
        b = holed_block(max(8, int(round(1 / h))))
        pts, tets = b.points, b.tetrahedra()[0].astype(np.int64)
    meshio.write(path, meshio.Mesh(pts, [("tetra", tets)], point_data={"p": field(pts).astype(np.float32)}))
    return path


def transfer_function() -> diaphane.TransferFunction:
    return diaphane.TransferFunction(colors=[(0.0, 0.1, 0.3, 0.9), (0.55, 0.9, 0.8, 0.2), (1.2, 0.9, 0.1, 0.1)],
                                     opacities=[(0.0, 0.02), (0.5, 0.25), (0.8, 0.6), (1.2, 0.3)],
                                     domain=(0.0, 1.2))


def reference_image(mesh, cam, tf, w, h, u) -> np.ndarray:
    """The numpy reference at w x h, each pixel's ray tested only against the
    tetrahedra whose projected bounding box holds it (8x8 pixel bins)."""
    tets = mesh.tetrahedra()[0].astype(np.int64)
    pts = mesh.points
    values = mesh.point_data["p"].astype(float)
    f, r, up = cam.basis()
    rel = pts - np.asarray(cam.position)
    z = rel @ f
    th = np.tan(np.radians(cam.fov) / 2)
    px = ((rel @ r) / (z * th * w / h) + 1) * 0.5 * w
    py = (1 - (rel @ up) / (z * th)) * 0.5 * h
    tx0 = np.floor(px[tets].min(1) / 8 - 0.2).astype(int).clip(0, (w - 1) // 8)
    tx1 = np.floor(px[tets].max(1) / 8 + 0.2).astype(int).clip(0, (w - 1) // 8)
    ty0 = np.floor(py[tets].min(1) / 8 - 0.2).astype(int).clip(0, (h - 1) // 8)
    ty1 = np.floor(py[tets].max(1) / 8 + 0.2).astype(int).clip(0, (h - 1) // 8)
    bins: dict[tuple[int, int], list[int]] = {}
    for t in range(len(tets)):
        for by in range(ty0[t], ty1[t] + 1):
            for bx in range(tx0[t], tx1[t] + 1):
                bins.setdefault((bx, by), []).append(t)
    o, d = ref.rays(cam, w, h)
    out = np.zeros((h, w, 3))
    for (bx, by), cand in bins.items():
        sub = tets[np.array(cand)]
        for y in range(by * 8, min(h, by * 8 + 8)):
            for x in range(bx * 8, min(w, bx * 8 + 8)):
                t0, t1, v0, v1 = ref.segments(pts, sub, values, False, o[y, x], d[y, x])
                if len(t0) == 0:
                    continue
                k = 24
                fr = (np.arange(k) + 0.5) / k
                v = (v0[:, None] + (v1 - v0)[:, None] * fr).ravel()
                ds = np.repeat((t1 - t0) / k, k)
                rgb, alpha = ref._tf_eval(tf, v)
                a = 1 - np.exp(np.log1p(-np.minimum(alpha, 1 - 1e-15)) / u * ds)
                trans = np.concatenate([[1.0], np.cumprod(1 - a)[:-1]])
                out[y, x] = (trans[:, None] * a[:, None] * rgb).sum(0)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=float, default=0.05, help="Gmsh element size (smaller: more tetrahedra)")
    ap.add_argument("--pixels", type=int, default=512, help="timed image size (square)")
    ap.add_argument("--check", type=int, default=96, help="image size of the agreement check (square)")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--mappers", default=",".join(MAPPERS))
    ap.add_argument("--early-termination", default="0.99", help="diaphane's (default 0.99, as render(); off: exact)")
    ap.add_argument("--orbit", type=int, default=1,
                    help="views around the mesh (azimuth 30 + 360 k / N, elevation 20): frames cycle through "
                         "them, each pair of frames on the same view; agreement over all of them")
    ap.add_argument("--json", default=None, help="write the results here")
    args = ap.parse_args()
    et = None if args.early_termination == "off" else float(args.early_termination)
    folder = tempfile.mkdtemp(prefix="diaphane-bench-mesh-")
    path = make_mesh(folder, args.size)
    mesh = diaphane.open_mesh(path)
    tf = transfer_function()
    u = mesh.median_edge_length
    w = h = args.pixels
    if args.orbit < 1:
        ap.error(f"--orbit must be at least 1, got {args.orbit}")
    cams = [diaphane.Camera.fit(mesh, 30 + 360 * k / args.orbit, 20) for k in range(args.orbit)]
    cfg = {"file": path, "colors": [list(p) for p in tf.colors], "opacities": [list(p) for p in tf.opacities],
           "unit_distance": u, "cameras": [c.to_dict() for c in cams], "pixels": [w, h], "check": [args.check, args.check],
           "reps": args.reps, "mappers": args.mappers.split(","), "out": folder}
    cfg_path = os.path.join(folder, "cfg.json")
    with open(cfg_path, "w") as fh:
        json.dump(cfg, fh)
    script = os.path.join(folder, "pv.py")
    with open(script, "w") as fh:
        fh.write(PV_SCRIPT)
    xvfb = subprocess.Popen(["Xvfb", ":47", "-screen", "0", "1280x1024x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    # wait for the display's socket (a busy machine may take seconds)
    for _ in range(100):
        if os.path.exists("/tmp/.X11-unix/X47"):
            break
        time.sleep(0.1)
    time.sleep(0.5)
    env = dict(os.environ, DISPLAY=":47", LP_NUM_THREADS=str(args.threads))
    times: dict[str, list[float]] = {"diaphane": []}
    paired: dict[str, list[float]] = {}
    fifo = os.path.join(folder, "commands")
    os.mkfifo(fifo)
    pv = subprocess.Popen(["pvbatch", script, cfg_path, fifo], env=env, stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True)
    commands = None

    def ask(line: str) -> str:
        commands.write(line + "\n")
        commands.flush()
        return answer()

    def answer() -> str:
        for out in pv.stdout:
            if out.startswith("@@ "):
                return out[3:].strip()
        raise SystemExit(f"pvbatch failed: {pv.stderr.read()[-2000:]}")

    def one_frame(k: int = 0) -> float:
        t0 = time.perf_counter()
        diaphane.render(mesh, cams[k], tf, w, h, unit_distance=u, threads=args.threads, early_termination=et)
        return time.perf_counter() - t0

    try:
        answer()  # ready
        commands = open(fifo, "w")
        one_frame()
        # one frame each in turn, so that both see the same state of a shared machine
        for m in cfg["mappers"]:
            ask(f"select {m}")
            times[m], paired[m] = [], []
            for i in range(args.rounds * args.reps):
                k = i % args.orbit
                paired[m].append(one_frame(k))
                times[m].append(float(ask(f"frame {k}")))
            for k in range(args.orbit):
                ask(f"check {k} {m}")
            times["diaphane"].extend(paired[m])
        commands.write("quit\n")
        commands.close()
        pv.wait(timeout=60)
    finally:
        if pv.poll() is None:
            pv.kill()
        xvfb.terminate()
    c = args.check
    # every view's image, stacked: the errors are over all of them
    want = np.stack([reference_image(mesh, cam, tf, c, c, u) for cam in cams])
    images = {"diaphane": np.stack([diaphane.render(mesh, cam, tf, c, c, unit_distance=u, early_termination=et)
                                    .rgba[..., :3] for cam in cams])}
    for m in cfg["mappers"]:
        images[m] = np.stack([np.load(os.path.join(folder, m.replace(" ", "_") + f"_{k}.npy"))
                              for k in range(args.orbit)]).astype(float) / 255
    rows = []
    for name, ts in times.items():
        err = np.abs(images[name] - want)
        rows.append({"renderer": name, "frame_s": statistics.median(ts), "frames": len(ts), "times_s": ts,
                     "mean_abs": float(err.mean()), "p99_abs": float(np.percentile(err, 99)),
                     "max_abs": float(err.max())})
    # a mapper's ratio: against the diaphane frames interleaved with its own
    ratio = {name: statistics.median(ts) / statistics.median(paired[name]) for name, ts in times.items() if name in paired}
    ratio["diaphane"] = 1.0
    views = "one view" if args.orbit == 1 else f"an orbit of {args.orbit} views"
    print(f"mesh: {mesh.n_cells} tetrahedra, {w}x{h}, {views}, {args.threads} threads, diaphane early termination "
          f"{args.early_termination}; agreement at {c}x{c} with the numpy reference (RGB 0..1)")
    print("| renderer | frame ms | x diaphane | mean abs | p99 abs | max abs |\n|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['renderer']} | {r['frame_s'] * 1e3:.0f} | {ratio[r['renderer']]:.2f} | {r['mean_abs']:.4f} | "
              f"{r['p99_abs']:.4f} | {r['max_abs']:.3f} |")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"cells": mesh.n_cells, "pixels": w, "threads": args.threads, "unit_distance": u,
                       "orbit": [c.to_dict() for c in cams], "rows": rows}, fh, indent=2)
    shutil.rmtree(folder, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""VTK's CPU ray caster as a measured peer for diaphane.

About this peer
---------------
``vtkFixedPointVolumeRayCastMapper`` is VTK's software ray caster: it casts one
ray per pixel from the near clipping plane, samples the volume trilinearly at a
fixed world-space distance, classifies each interpolated sample through a
32768-entry lookup table, and composites front to back in 15-bit fixed point,
stopping a ray once its remaining transparency drops below 255/32767 (accumulated
opacity above ~0.992).  It then hands its image to the OpenGL display helper,
which draws it as a texture over the viewport.

Every setting below is there to make it render the scene that diaphane renders,
and nothing more (checked against the mapper's source, Rendering/Volume/
vtkFixedPointVolumeRayCastMapper.{h,cxx} and Rendering/VolumeOpenGL2/
vtkOpenGLRayCastImageDisplayHelper.cxx):

- ``SetAutoAdjustSampleDistances(0)``: otherwise the mapper changes the image
  sample distance (and, for an "interactive" allocated render time, the ray
  sample distance) from frame to frame to meet a frame rate.
- ``SetLockSampleDistanceToInputSpacing(0)``: when on, the mapper *replaces* the
  sample distance with half the average voxel spacing (less for volumes under
  100 voxels a side) whatever ``SetSampleDistance`` said.  For an isotropic
  256^3 volume that equals the half-voxel step of the benchmark, so locking
  changes nothing there, but it would silently override the fine step of the
  high-sample-rate reference; off, ``SetSampleDistance`` is what is used (checked
  after each render, see ``VtkScene.frame``).
- ``SetSampleDistance(d)``: world-space distance between samples along each ray
  (the ray direction is normalised in world space, then scaled by ``d``).
- ``SetImageSampleDistance(1)``: one ray per pixel.
- ``SetNumberOfThreads(n)``: the mapper's ``vtkMultiThreader`` interleaves scan
  lines over ``n`` threads.  ``vtkSMPTools.Initialize(n)`` bounds the SMP
  back-end too (the space-leaping min/max filter may run on it when the transfer
  function changes).
- ``vtkVolumeProperty``: linear interpolation (the default is nearest), shading
  off, independent components, and ``SetScalarOpacityUnitDistance(min(spacing))``:
  VTK corrects each opacity-table entry by ``1 - (1 - a) ** (d / unit)``, which is
  diaphane's per-voxel-step convention when ``unit = min(spacing)``.  The
  gradient-opacity function is left at its default constant 1, so the mapper takes
  its plain composite path (no gradients are computed).
- ``IntermixIntersectingGeometry`` stays off (there is no geometry) and the
  final colour window/level stay at their identity defaults.
- The window has no multisampling; the background is black, so the premultiplied
  image over it is the image itself.

The display step resamples.  The helper draws the ray-cast image (a bounding
rectangle of the volume, N pixels wide) on a quad N pixels wide whose texture
coordinates run from the first to the last *texel centre*, i.e. it stretches
N-1 texels over N pixels with bilinear filtering: the framebuffer image is
shifted by up to half a pixel towards the rectangle's edges and slightly
blurred (measured: mean 0.3/255, max 138/255 against the ray-cast image on the
Marschner-Lobb scene at 512^2).  ``VtkScene.image(source="raycast")`` therefore
reads the mapper's own ray-cast image (15-bit premultiplied RGBA, through the
pointer that ``vtkFixedPointRayCastImage.GetImage()`` returns) and places it in
the viewport the way the ray caster addressed its pixels; ``source=
"framebuffer"`` reads what VTK shows on screen.  The ray-cast image is the one to
judge the ray caster by; both are reported by the benchmark.

Timing: ``frame()`` renders one frame and returns three times, in seconds:
``cast`` (the mapper's multithreaded ray casting only, between its
VolumeMapperRenderStart/End events), ``draw`` (the mapper's whole ``Render``:
per-frame set-up, casting and drawing the texture, VTK's own ``TimeToDraw``)
and ``wall`` (``vtkRenderWindow.Render()`` as seen from Python).

Offscreen: set ``VTK_DEFAULT_OPENGL_WINDOW=vtkEGLRenderWindow`` (Mesa's EGL with
its software driver works without a display: Debian ``libegl1 libegl-mesa0
libgl1-mesa-dri``) or ``vtkOSOpenGLRenderWindow`` (Debian ``libosmesa6``) before
VTK is imported; this module sets EGL when nothing is set.
"""

from __future__ import annotations

import ctypes
import os
import re
import time
from dataclasses import dataclass

os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")

import numpy as np  # noqa: E402
from vtkmodules.util import numpy_support  # noqa: E402
from vtkmodules.vtkCommonCore import vtkCommand, vtkSMPTools, vtkUnsignedCharArray  # noqa: E402
from vtkmodules.vtkCommonDataModel import vtkImageData, vtkPiecewiseFunction  # noqa: E402
from vtkmodules.vtkRenderingCore import (  # noqa: E402
    vtkColorTransferFunction,
    vtkRenderer,
    vtkRenderWindow,
    vtkVolume,
    vtkVolumeProperty,
)
from vtkmodules.vtkRenderingVolume import vtkFixedPointVolumeRayCastMapper  # noqa: E402

# Registers the OpenGL implementations (render window, ray-cast image display helper).
import vtkmodules.vtkRenderingOpenGL2  # noqa: E402,F401
import vtkmodules.vtkRenderingVolumeOpenGL2  # noqa: E402,F401

import vtkmodules  # noqa: E402

VTK_VERSION = vtkmodules.__version__


@dataclass(frozen=True)
class View:
    """A perspective camera in diaphane's terms (fov = VTK's vertical view angle)."""

    position: tuple
    focal_point: tuple
    view_up: tuple
    fov: float


def _image_data(volume: np.ndarray, spacing, origin) -> tuple[vtkImageData, np.ndarray]:
    """Wrap a [z, y, x] C-order float32 array as vtkImageData without a copy.

    C order with x fastest is VTK's point order (x fastest, then y, then z), so
    the flat view of the array is the point-data array as it stands.
    """
    if volume.ndim != 3:
        raise ValueError(f"volume must be 3-D [z, y, x], got shape {volume.shape}")
    if volume.dtype != np.float32:
        raise ValueError(f"volume must be float32, got {volume.dtype}")
    if not volume.flags.c_contiguous:
        raise ValueError("volume must be C-contiguous ([z, y, x], x fastest)")
    nz, ny, nx = volume.shape
    img = vtkImageData()
    img.SetDimensions(nx, ny, nz)
    img.SetSpacing(*map(float, spacing))
    img.SetOrigin(*map(float, origin))
    flat = volume.reshape(-1)
    arr = numpy_support.numpy_to_vtk(flat, deep=False)
    arr.SetName("scalars")
    img.GetPointData().SetScalars(arr)
    return img, flat


def _pointer(swig_string: str) -> int:
    m = re.fullmatch(r"_([0-9a-fA-F]+)_p_void", swig_string)
    if not m:
        raise RuntimeError(f"unexpected pointer from GetImage(): {swig_string!r}")
    return int(m.group(1), 16)


class VtkScene:
    """One volume, transfer function and render window, re-rendered frame by frame.

    Parameters
    ----------
    volume : float32 array [z, y, x], C order (kept referenced, not copied)
    spacing, origin : (x, y, z) world units
    colors : [(value, r, g, b), ...] in data units
    opacities : [(value, alpha), ...] in data units, alpha per min(spacing) of travel
    threads : ray-casting threads
    shade : gradient shading with VTK's defaults (ambient 0.1, diffuse 0.7,
        specular 0.2, power 10; the renderer's automatic headlight); the fixed-point
        mapper then shades with its encoded normals, computed once per volume
    """

    def __init__(self, volume, spacing, origin, colors, opacities, threads: int, shade: bool = False):
        self.threads = int(threads)
        vtkSMPTools.Initialize(self.threads)
        self._image_data, self._keep = _image_data(volume, spacing, origin)
        self.unit = float(min(spacing))

        ctf = vtkColorTransferFunction()
        for v, r, g, b in colors:
            ctf.AddRGBPoint(float(v), float(r), float(g), float(b))
        otf = vtkPiecewiseFunction()
        for v, a in opacities:
            otf.AddPoint(float(v), float(a))
        prop = vtkVolumeProperty()
        prop.SetColor(ctf)
        prop.SetScalarOpacity(otf)
        prop.SetInterpolationTypeToLinear()
        if shade:
            prop.ShadeOn()
        else:
            prop.ShadeOff()
        prop.IndependentComponentsOn()
        prop.SetScalarOpacityUnitDistance(self.unit)

        mapper = self.make_mapper()
        mapper.SetInputData(self._image_data)
        mapper.SetBlendModeToComposite()
        mapper.SetAutoAdjustSampleDistances(0)
        mapper.SetLockSampleDistanceToInputSpacing(0)
        mapper.SetImageSampleDistance(1.0)
        self.mapper = mapper

        vol = vtkVolume()
        vol.SetMapper(mapper)
        vol.SetProperty(prop)
        self._props = (ctf, otf, prop, vol)

        ren = vtkRenderer()
        ren.SetBackground(0.0, 0.0, 0.0)
        ren.AddVolume(vol)
        win = vtkRenderWindow()
        win.SetOffScreenRendering(1)
        win.SetMultiSamples(0)
        win.AddRenderer(ren)
        self.renderer, self.window = ren, win

        self._cast_start = 0.0
        self._cast_seconds = 0.0
        mapper.AddObserver(vtkCommand.VolumeMapperRenderStartEvent, self._on_cast_start)
        mapper.AddObserver(vtkCommand.VolumeMapperRenderEndEvent, self._on_cast_end)
        self.sample_distance = None
        self.size = None

    def make_mapper(self):
        """The mapper (the GPU peer, vtk_gpu_peer.py, makes its own)."""
        mapper = vtkFixedPointVolumeRayCastMapper()
        mapper.IntermixIntersectingGeometryOff()
        mapper.SetNumberOfThreads(self.threads)
        return mapper

    def _on_cast_start(self, *_):
        self._cast_start = time.perf_counter()

    def _on_cast_end(self, *_):
        self._cast_seconds = time.perf_counter() - self._cast_start

    def set_view(self, view: View, width: int, height: int, sample_distance: float):
        """Camera, image size and sample distance (world units) for the next frames."""
        self.window.SetSize(int(width), int(height))
        cam = self.renderer.GetActiveCamera()
        cam.ParallelProjectionOff()
        cam.UseHorizontalViewAngleOff()
        cam.SetPosition(*map(float, view.position))
        cam.SetFocalPoint(*map(float, view.focal_point))
        cam.SetViewUp(*map(float, view.view_up))
        cam.SetViewAngle(float(view.fov))
        self.renderer.ResetCameraClippingRange()
        self.mapper.SetSampleDistance(float(sample_distance))
        self.sample_distance = float(sample_distance)
        self.size = (int(width), int(height))

    def frame(self) -> dict:
        """Render one frame; return {"cast", "draw", "wall"} in seconds."""
        self._cast_seconds = float("nan")
        t0 = time.perf_counter()
        self.window.Render()
        wall = time.perf_counter() - t0
        used = self.mapper.GetSampleDistance()
        if abs(used - self.sample_distance) > 1e-6 * self.sample_distance:
            raise RuntimeError(
                f"VTK used sample distance {used}, asked for {self.sample_distance}"
            )
        return {"cast": self._cast_seconds, "draw": self.mapper.GetTimeToDraw(), "wall": wall}

    def raycast_rgba(self) -> np.ndarray:
        """The mapper's last ray-cast image over the viewport: H x W x 4 float64,
        premultiplied, row 0 = top, in [0, 1] (15-bit values / 32767)."""
        rci = self.mapper.GetRayCastImage()
        mw, mh = rci.GetImageMemorySize()
        uw, uh = rci.GetImageInUseSize()
        ox, oy = rci.GetImageOrigin()
        vw, vh = rci.GetImageViewportSize()
        if (vw, vh) != self.size:
            raise RuntimeError(f"ray-cast viewport {(vw, vh)} != window size {self.size}")
        buf = (ctypes.c_uint16 * (mw * mh * 4)).from_address(_pointer(rci.GetImage()))
        raw = np.ctypeslib.as_array(buf).reshape(mh, mw, 4)
        out = np.zeros((vh, vw, 4), np.float64)
        h, w = min(uh, vh - oy), min(uw, vw - ox)
        out[oy : oy + h, ox : ox + w] = raw[:h, :w] / 32767.0
        return out[::-1].copy()

    def image(self, source: str = "raycast") -> np.ndarray:
        """RGB uint8 H x W x 3, row 0 = top, over black.

        source="raycast": the ray caster's own image, rounded to 8 bits the way the
        display path would (value * 2 / 65535, as the helper's 16-bit texture times
        its pixel scale of 2); source="framebuffer": what VTK drew in the window.
        """
        if source == "raycast":
            rgb = self.raycast_rgba()[..., :3] * (32767.0 * 2.0 / 65535.0)
            return np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
        if source == "framebuffer":
            w, h = self.size
            arr = vtkUnsignedCharArray()
            self.window.GetPixelData(0, 0, w - 1, h - 1, 0, arr, 0)
            return numpy_support.vtk_to_numpy(arr).reshape(h, w, 3)[::-1].copy()
        raise ValueError(f"source must be 'raycast' or 'framebuffer', got {source!r}")


def render_vtk(
    volume,
    spacing,
    origin,
    colors,
    opacities,
    view: View,
    width: int,
    height: int,
    sample_distance: float,
    threads: int,
    reps: int = 5,
    warmup: int = 1,
    source: str = "raycast",
):
    """Render a scene with VTK's CPU ray caster.

    Returns ``(image, times)``: the RGB uint8 H x W x 3 image (row 0 = top, black
    background) of the last frame, and a list of ``reps`` dicts of per-frame
    seconds {"cast", "draw", "wall"} measured after ``warmup`` untimed frames.
    """
    scene = VtkScene(volume, spacing, origin, colors, opacities, threads)
    scene.set_view(view, width, height, sample_distance)
    for _ in range(warmup):
        scene.frame()
    times = [scene.frame() for _ in range(reps)]
    return scene.image(source), times


def _main():
    import argparse
    import json
    import sys

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import bench_vtk

    ap = argparse.ArgumentParser(description="Render the benchmark scene with VTK only.")
    ap.add_argument("--sizes", default="512,1024")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--out", default="bench-results/vtk-peer")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)

    sc = bench_vtk.make_scene()
    results = []
    for threads in [int(t) for t in args.threads.split(",")]:
        scene = VtkScene(sc.volume, sc.spacing, sc.origin, sc.colors, sc.opacities, threads)
        for size in [int(s) for s in args.sizes.split(",")]:
            scene.set_view(sc.view, size, size, sc.step_voxels * sc.unit)
            scene.frame()
            times = [scene.frame() for _ in range(args.reps)]
            med = {k: float(np.median([t[k] for t in times])) for k in ("cast", "draw", "wall")}
            results.append({"threads": threads, "size": size, "median_s": med})
            print(
                f"threads={threads} size={size}^2  cast {med['cast'] * 1e3:8.1f} ms  "
                f"draw {med['draw'] * 1e3:8.1f} ms  wall {med['wall'] * 1e3:8.1f} ms"
            )
            for source in ("raycast", "framebuffer"):
                bench_vtk.save_png(
                    os.path.join(args.out, f"vtk_{size}_t{threads}_{source}.png"),
                    scene.image(source),
                )
    with open(os.path.join(args.out, "vtk_peer.json"), "w") as f:
        json.dump({"vtk": VTK_VERSION, "results": results}, f, indent=2)


if __name__ == "__main__":
    _main()

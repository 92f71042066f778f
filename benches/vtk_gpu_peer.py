"""VTK's GPU ray caster as a measured peer for diaphane's GPU backend.

About this peer
---------------
``vtkGPUVolumeRayCastMapper`` (its OpenGL implementation,
``vtkOpenGLGPUVolumeRayCastMapper``) draws the volume's bounding box and casts
one ray per fragment in a generated GLSL fragment shader: the volume is a 3D
texture sampled with the texture unit's trilinear filter, colour and opacity
come from 1D lookup textures, and the ray is composited front to back until its
opacity passes a threshold.  Without a GPU, Mesa's llvmpipe runs that OpenGL on
the CPU, as Mesa's lavapipe runs diaphane's Vulkan compute shader: the two are
the same kind of software device (both are Mesa's gallivm, with the same
threads), so their frame times compare the shaders and frame loops, not the
hardware.

The scene is set up by ``vtk_peer.VtkScene`` (the CPU peer), whose settings
make VTK render what diaphane renders; for this mapper they mean:
``SetAutoAdjustSampleDistances(0)`` and ``SetLockSampleDistanceToInputSpacing(0)``
(otherwise the mapper picks its own sample distance, and the auto mode lowers it
while it misses an interactive frame rate; the distance used is checked after
every frame), ``SetImageSampleDistance(1)`` (one ray per pixel), linear
interpolation, shading off, ``SetScalarOpacityUnitDistance(min spacing)``, a
black background, no multisampling, offscreen EGL (Mesa: llvmpipe).  Here in
addition ``UseJitteringOff()``: diaphane's GPU path is not jittered either.

Timing: ``frame()`` returns ``render`` (``vtkRenderWindow.Render()``) and
``wall`` (render plus reading the RGBA image back into host memory, which waits
for the device to finish: the same span as diaphane's render call, whose image
arrives in host memory).  The headline comparison uses ``wall``.
"""

from __future__ import annotations

import time

import numpy as np
from vtkmodules.util import numpy_support
from vtkmodules.vtkCommonCore import vtkFloatArray
from vtkmodules.vtkRenderingVolumeOpenGL2 import vtkOpenGLGPUVolumeRayCastMapper

from vtk_peer import VtkScene


class VtkGpuScene(VtkScene):
    """:class:`vtk_peer.VtkScene` with VTK's GPU mapper; views are diaphane
    cameras (or anything with position, focal_point, view_up, fov)."""

    def __init__(self, volume, spacing, origin, colors, opacities, threads: int = 1):
        self._pixels = vtkFloatArray()
        super().__init__(volume, spacing, origin, colors, opacities, threads)

    def make_mapper(self):
        mapper = vtkOpenGLGPUVolumeRayCastMapper()
        mapper.UseJitteringOff()
        return mapper

    def frame(self) -> dict:
        """Render one frame and read it back; {"render", "wall"} in seconds."""
        t0 = time.perf_counter()
        self.window.Render()
        t1 = time.perf_counter()
        w, h = self.size
        self.window.GetRGBAPixelData(0, 0, w - 1, h - 1, 0, self._pixels, 0)
        t2 = time.perf_counter()
        used = self.mapper.GetSampleDistance()
        if abs(used - self.sample_distance) > 1e-6 * self.sample_distance:
            raise RuntimeError(f"VTK used sample distance {used}, asked for {self.sample_distance}")
        return {"render": t1 - t0, "wall": t2 - t0}

    def rgba(self) -> np.ndarray:
        """The last frame: H x W x 4 float32 in [0, 1], row 0 = top (over black,
        so its RGB is the premultiplied colour)."""
        w, h = self.size
        arr = numpy_support.vtk_to_numpy(self._pixels).reshape(h, w, 4)
        return arr[::-1].astype(np.float32)

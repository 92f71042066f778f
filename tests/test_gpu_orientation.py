"""The GPU backend renders oriented volumes like the CPU (its rays come from the
same RenderParams.ray_frame), within test_gpu.py's float32 tolerance; bricked
GPU volumes (a small budget) order their bricks in the index frame too."""

from __future__ import annotations

import math

import numpy as np
import pytest

import diaphane
from diaphane.render import gpu_info, gpu_unavailable_reason

from conftest import smooth_field

if gpu_info() is None:
    pytest.skip(f"no GPU adapter: {gpu_unavailable_reason()}", allow_module_level=True)


@pytest.mark.parametrize("budget", [None, 300_000])
def test_gpu_oriented_volume_matches_the_cpu(budget):
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    flip_rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([-1.0, 1.0, 1.0])
    vol = diaphane.Volume(smooth_field((60, 52, 44), seed=4), (1.0, 1.2, 0.9), (1, -2, 3), flip_rot)
    lo, hi = vol.value_range
    tf = diaphane.TransferFunction([(lo, 0.1, 0.2, 0.9), (hi, 0.9, 0.1, 0.1)], [(lo, 0.0), (hi, 0.3)], (lo, hi))
    cam = diaphane.Camera.fit(vol, azimuth=40, elevation=25)
    cpu = diaphane.render(vol, cam, tf, 48, 40, early_termination=None)
    gpu = diaphane.render(vol, cam, tf, 48, 40, early_termination=None, renderer="gpu", gpu_budget=budget)
    assert cpu.rgba[..., 3].max() > 0.2
    d = np.abs(cpu.rgba - gpu.rgba)
    assert d.max() <= 2e-4 and d.mean() <= 2e-5, (d.max(), d.mean())

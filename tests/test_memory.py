"""The renderer never copies the volume: rendering a 2 GiB uint16 volume at 1024²
adds well under 300 MiB to the peak memory of the process.

Run in a fresh subprocess so the measurement is the process's own peak resident
set (ru_maxrss) before and after the render, with the volume already resident.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

CODE = r"""
import resource, sys
import numpy as np
import diaphane

n = 1024  # 1024**3 uint16 = 2 GiB
vol_arr = np.empty((n, n, n), np.uint16)
c = np.linspace(-1, 1, n, dtype=np.float32)
yy, xx = np.meshgrid(c, c, indexing="ij")
r2 = xx * xx + yy * yy
for k in range(n):  # slab by slab: a hollow sphere with a smooth shell
    r = np.sqrt(r2 + c[k] * c[k])
    vol_arr[k] = (np.clip(1 - np.abs(r - 0.7) * 8, 0, 1) * 60000).astype(np.uint16)
vol = diaphane.Volume(vol_arr)
tf = diaphane.TransferFunction.preset("bone", (0, 60000), "high", 0.3)
cam = diaphane.Camera.fit(vol, 30, 20)
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
img = diaphane.render(vol, cam, tf, 1024, 1024, shading=True)
img.to_uint8()
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
assert img.rgba[..., 3].max() > 0.5
print((after - before) / 1024.0, img.stats["seconds"])
"""


@pytest.mark.slow
def test_rendering_a_2gib_volume_adds_little_memory():
    try:
        pages = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError):
        pages = 0
    if pages and pages < 6 * 2**30:
        pytest.skip(f"needs about 6 GiB of memory, the machine has {pages / 2**30:.1f} GiB")
    r = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    added_mib, seconds = (float(x) for x in r.stdout.split())
    assert added_mib < 300, f"rendering added {added_mib:.0f} MiB to the peak (limit 300)"

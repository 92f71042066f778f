"""Shared fixtures and helpers for the test suite."""

from __future__ import annotations

import os

import numpy as np
import pytest

# Mesa's software Vulkan driver warns without a runtime folder; give it a private one
if "XDG_RUNTIME_DIR" not in os.environ:
    import tempfile
    _xdg = tempfile.mkdtemp(prefix="diaphane-xdg-")
    os.chmod(_xdg, 0o700)
    os.environ["XDG_RUNTIME_DIR"] = _xdg


def smooth_field(dims, seed=0, dtype=np.float32):
    """A smooth analytic field with some noise, indexed [z, y, x], scaled to [0, 1]
    (float) or the full range (integers)."""
    nx, ny, nz = dims
    z, y, x = np.meshgrid(np.linspace(-1, 1, nz), np.linspace(-1, 1, ny), np.linspace(-1, 1, nx),
                          indexing="ij")
    rng = np.random.default_rng(seed)
    f = (np.sin(3 * x + 1) * np.cos(2 * y - 0.5) + np.sin(4 * z) * 0.5 + (x * y + z) * 0.7
         + rng.normal(0, 0.05, x.shape))
    f = (f - f.min()) / (f.max() - f.min())
    dt = np.dtype(dtype)
    if dt.kind in "ui":
        info = np.iinfo(dt)
        lo = max(info.min, -2000) if dt.kind == "i" else 0
        hi = min(info.max, 3000) if dt.kind == "i" else info.max
        return np.rint(lo + f * (hi - lo)).astype(dt)
    return f.astype(dt)


@pytest.fixture
def artifacts(tmp_path):
    """Folder for images written when a comparison fails."""
    d = tmp_path / "artifacts"
    d.mkdir()
    return d


def save_comparison(folder, name, actual_rgba, expected_rgba):
    """Write actual, expected and |difference| (scaled) images; return the folder."""
    from diaphane import _native
    folder = os.fspath(folder)
    os.makedirs(folder, exist_ok=True)
    diff = np.abs(actual_rgba.astype(np.float32) - expected_rgba.astype(np.float32))
    scale = 1.0 / max(float(diff.max()), 1e-12)
    for label, img in (("actual", actual_rgba), ("expected", expected_rgba),
                       ("difference", np.clip(diff * scale, 0, 1))):
        rgba = np.ascontiguousarray(img, np.float32)
        if label == "difference":
            rgba[..., 3] = 1.0
        png = _native.encode_png(_native.to_rgb8(rgba, (0.0, 0.0, 0.0)), True)
        with open(os.path.join(folder, f"{name}-{label}.png"), "wb") as fh:
            fh.write(png)
    return folder


#: the launcher that comes with the mpich wheel, next to the interpreter
MPIEXEC = os.path.join(os.path.dirname(__import__("sys").executable), "mpiexec")


def mpi_missing() -> str | None:
    """Why the MPI tests cannot run here, or None."""
    import shutil
    try:
        import mpi4py  # noqa: F401
    except ImportError:
        return "mpi4py is not installed (pip install mpi4py mpich)"
    if not os.path.exists(MPIEXEC) and not shutil.which("mpiexec"):
        return "no mpiexec next to the interpreter (pip install mpich)"
    return None
def interrupted_run(code: str, wait: float = 1.0, timeout: float = 120) -> str:
    """Run ``code`` in a fresh interpreter; once it prints ``ready``, wait
    ``wait`` seconds and send it SIGINT (Ctrl-C).  Returns what it printed next."""
    import signal
    import subprocess
    import sys
    import time
    # a shell that starts a job in the background (no job control) leaves SIGINT
    # ignored, and a Python started with SIGINT ignored never raises
    # KeyboardInterrupt: the child gets the default disposition back, as a
    # terminal's Ctrl-C would find it
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert p.stdout.readline().strip() == "ready"
    time.sleep(wait)
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=timeout)
    return out

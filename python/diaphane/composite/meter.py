"""The image kernels of compositing timed inside real frames.

``bench --parallel sort-last --probe-kernels`` runs its frames inside
:func:`metering`: every blend, clear, encode, decode, placing and bounding
box that :func:`~.execute.execute` and :func:`~.execute.gather` do is timed
and counted in pixels, per rank (per thread, for the in-process
communicator's thread ranks).  The clock is the process's CPU time: it
leaves out the time a rank waits for a core it shares with other ranks (the
simulator shares a host's cores among its actors itself) and takes in the
native thread pool's work (the bounding box scans rows in parallel); with the
in-process communicator's thread ranks it counts the other ranks' work too.  The rates
come out under the simulator's names (:data:`~diaphane.simulate.calibrate.PIXEL_KERNELS`),
so that the comparison with the model can price each rank's steps at what
they cost inside its frames.  On this development VM the same kernels run 2–3×
slower there than when probed alone between frames (docs/simulation.md).
Outside :func:`metering` a kernel call pays one thread-local lookup.
"""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager
from typing import Callable, Iterator, TypeVar

T = TypeVar("T")

_local = threading.local()


class KernelMeter:
    """Seconds and pixels per kernel name."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.pixels: dict[str, int] = {}

    def add(self, kernel: str, seconds: float, npix: int) -> None:
        self.seconds[kernel] = self.seconds.get(kernel, 0.0) + seconds
        self.pixels[kernel] = self.pixels.get(kernel, 0) + int(npix)

    def rates(self, min_pixels: int = 1) -> dict[str, float]:
        """Seconds per pixel of every kernel that saw at least ``min_pixels``."""
        return {k: self.seconds[k] / n for k, n in self.pixels.items() if n >= min_pixels}


def active() -> KernelMeter | None:
    """The meter of this thread's :func:`metering`, if any."""
    return getattr(_local, "meter", None)


@contextmanager
def metering() -> Iterator[KernelMeter]:
    """Time this thread's compositing kernels until the block ends."""
    prev = active()
    _local.meter = m = KernelMeter()
    try:
        yield m
    finally:
        _local.meter = prev


def timed(kernel: str | Callable[[T], str], npix: int, fn: Callable[..., T], *args, **kwargs) -> T:
    """``fn(*args, **kwargs)``, timed as ``npix`` pixels of ``kernel`` while
    metering (``kernel`` may be a function of the result, for kernels whose
    dense and run-coded paths are priced apart)."""
    m = active()
    if m is None:
        return fn(*args, **kwargs)
    t0 = time.process_time()
    out = fn(*args, **kwargs)
    m.add(kernel(out) if callable(kernel) else kernel, time.process_time() - t0, npix)
    return out

"""The data-aware default transfer function, from the whole volume's histogram.

The domain stays the finite min/max of the whole volume (DESIGN §2).  Inside
it, the values up to the upper edge of the histogram's *background peaks* get
no opacity: the narrow peaks at the low end where air, a scanner's padding
outside its field of view or a zero background pile up, each taken up to
where it falls below 5% of its height.  The rest gets a gentle grayscale ramp
over robust percentiles of what remains (the 2nd to the 99.5th; convex, a
quarter of the peak half way), at most
:data:`DEFAULT_MAX_OPACITY` per voxel step, so interior structure shows.

Which peaks are background depends on the modality: for CT (Hounsfield
units) every narrow peak below −400 HU (padding at −2048 or −3024, air at
−1000); otherwise only the lowest one, when it is narrow.  The modality is
the file's when it says (DICOM ``Modality``, a NIfTI description), else a
heuristic on the histogram (:func:`guess_modality`), and can be given.

The histogram is the whole volume's: a driver reduces it across its ranks
(or samples a series like its value range), so every decomposition gets the
same default.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from ..errors import SceneError

#: bins of the histogram the default is computed from
HIST_BINS = 512

#: the most opacity per voxel step of the default (DESIGN §2 allows up to 0.3)
DEFAULT_MAX_OPACITY = 0.2

#: a peak ends where it falls below this fraction of its height
PEAK_FALL = 0.05

#: a background peak is at most this wide (fraction of the value range) and holds
#: at least this fraction of the voxels
PEAK_WIDTH = 0.1
PEAK_MASS = 0.01

#: CT background peaks lie below this (HU)
CT_BACKGROUND_HU = -400.0

ROBUST = (2.0, 99.5)


def _edges(lo: float, hi: float, bins: int) -> np.ndarray:
    return np.linspace(lo, hi, bins + 1)


def guess_modality(counts: Sequence[int], lo: float, hi: float) -> str | None:
    """``"CT"`` when the values look like Hounsfield units: a minimum between
    −3100 and −900 (air, or a scanner's padding), a maximum above 100, and at
    least 1% of the voxels near air (−1100 .. −900) or at the minimum (padding)."""
    h = np.asarray(counts, np.float64)
    if not (-3100.0 <= lo <= -900.0 and hi > 100.0) or h.sum() == 0:
        return None
    edges = _edges(lo, hi, len(h))
    mid = 0.5 * (edges[:-1] + edges[1:])
    air = h[(mid >= -1100) & (mid <= -900)].sum()
    return "CT" if max(air, h[0]) >= 0.01 * h.sum() else None


def _smooth(h: np.ndarray) -> np.ndarray:
    k = max(1, len(h) // 128) * 2 + 1
    return np.convolve(h, np.ones(k) / k, mode="same")


def background_cut(counts: Sequence[int], lo: float, hi: float, modality: str | None) -> float:
    """The value up to which the histogram's background peaks reach (``lo`` when none)."""
    h = np.asarray(counts, np.float64)
    n, total = len(h), h.sum()
    if total == 0 or hi <= lo:
        return lo
    s = _smooth(h)
    edges = _edges(lo, hi, n)
    cut, i = lo, 0
    while i < n:
        nz = np.flatnonzero(h[i:])
        if not len(nz):
            break
        start = p = i + int(nz[0])
        while p + 1 < n and s[p + 1] >= s[p]:
            p += 1
        end = p
        while end + 1 < n and s[end + 1] >= PEAK_FALL * s[p]:
            end += 1
        narrow = (end - start + 1) <= PEAK_WIDTH * n
        heavy = h[start:end + 1].sum() >= PEAK_MASS * total
        mode = 0.5 * (edges[p] + edges[p + 1])
        if modality == "CT":
            background = narrow and heavy and mode < CT_BACKGROUND_HU
        else:
            background = narrow and heavy and i == 0 and start <= PEAK_WIDTH * n
        if not background:
            break
        cut, i = float(edges[end + 1]), end + 1
        if modality != "CT":
            break
    return cut


def percentiles(counts: Sequence[int], lo: float, hi: float, qs: Sequence[float], above: float | None = None):
    """Percentiles ``qs`` (0..100) of the histogram's values, optionally of those above ``above``."""
    h = np.asarray(counts, np.float64).copy()
    edges = _edges(lo, hi, len(h))
    if above is not None:
        h[edges[1:] <= above] = 0
    cum = np.cumsum(h)
    if cum[-1] == 0:
        return [lo if q < 50 else hi for q in qs]
    out = []
    for q in qs:
        target = q / 100.0 * cum[-1]
        b = int(np.searchsorted(cum, target))
        b = min(b, len(h) - 1)
        before = cum[b - 1] if b else 0.0
        frac = (target - before) / h[b] if h[b] else 0.0
        out.append(float(edges[b] + frac * (edges[b + 1] - edges[b])))
    return out


class Analysis:
    """What the default and the percentile presets need of a volume's histogram."""

    def __init__(self, counts: Sequence[int], value_range: Sequence[float], modality: str | None = None) -> None:
        self.counts = np.asarray(counts, np.int64)
        self.lo, self.hi = float(value_range[0]), float(value_range[1])
        self.modality = modality or guess_modality(self.counts, self.lo, self.hi)
        self.cut = background_cut(self.counts, self.lo, self.hi, self.modality)

    def foreground_percentiles(self, qs: Sequence[float]) -> list[float]:
        return percentiles(self.counts, self.lo, self.hi, qs, above=self.cut if self.cut > self.lo else None)


def histogram_of(target: Any, bins: int = HIST_BINS):
    """The histogram a target carries: a :class:`~diaphane.Volume` computes its
    own, a :class:`~diaphane.Domain` has the one its driver reduced (or None)."""
    h = getattr(target, "histogram", None)
    if callable(h):
        return h(bins)
    return h


def default_transfer_function(target: Any, modality: str | None = None):
    """The data-aware default for ``target`` (a Volume, a Domain, or anything with
    ``value_range`` and ``histogram``); without a histogram, the plain ramp over
    the value range (:meth:`TransferFunction.default_for_range`)."""
    from .transfer import TransferFunction
    vr = getattr(target, "value_range", None)
    what = getattr(target, "name", None) or "the volume"
    lo, hi = vr if vr is not None else (math.nan, math.nan)
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise SceneError(f"{what} has no finite value; give a transfer function explicitly")
    counts = histogram_of(target) if hi > lo else None
    if counts is None or not np.asarray(counts).sum():
        return TransferFunction.default_for_range((lo, hi), what)
    a = Analysis(counts, (lo, hi), modality or getattr(target, "modality", None))
    p_lo, p_hi = a.foreground_percentiles(ROBUST)
    ramp_lo = max(a.cut, p_lo)
    if not p_hi > ramp_lo:
        ramp_lo, p_hi = a.cut, hi
    if not p_hi > ramp_lo:  # everything is background: show the ramp over the range
        return TransferFunction.default_for_range((lo, hi), what)
    m = DEFAULT_MAX_OPACITY
    # convex: the lower half of the ramp (most tissue) a quarter of the peak, so denser
    # structure shows through what surrounds it
    opacities = [(lo, 0.0), (a.cut, 0.0), (ramp_lo, 0.0), (0.5 * (ramp_lo + p_hi), 0.25 * m), (p_hi, m), (hi, m)]
    colors = [(lo, 0.0, 0.0, 0.0), (ramp_lo, 0.0, 0.0, 0.0), (p_hi, 1.0, 1.0, 1.0), (hi, 1.0, 1.0, 1.0)]
    name = "default" + (f" ({a.modality})" if a.modality else "")
    return TransferFunction(colors, opacities, (lo, hi), name=name)

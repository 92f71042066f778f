"""Transfer functions: piecewise-linear colour and opacity in data units.

The table the renderer uses is baked in Rust (``diaphane-core/src/transfer.rs``):
1024 entries over ``domain``, linearly interpolated, clamped outside it, and
opacity given per voxel step (``min(spacing)``) corrected for the actual step:
``a = 1 - (1 - a_tf) ** (dt / min(spacing))``.
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Sequence

import numpy as np

from .colormaps import COLORMAPS, colormap
from ..errors import SceneError

#: The most opacity per voxel step any default preset gives (DESIGN §2).
DEFAULT_MAX_OPACITY = 0.3

#: Opacity shapes of :meth:`TransferFunction.preset`, as (x, alpha/max) points on [0, 1].
OPACITY_SHAPES: dict[str, tuple[tuple[float, float], ...]] = {
    # transparent bottom tenth (air, background), then a linear ramp
    "ramp": ((0.0, 0.0), (0.1, 0.0), (1.0, 1.0)),
    "linear": ((0.0, 0.0), (1.0, 1.0)),
    "flat": ((0.0, 1.0), (1.0, 1.0)),
    # three narrow bands: an isosurface-like look
    "bands": ((0.0, 0.0), (0.22, 0.0), (0.25, 1.0), (0.28, 0.0), (0.47, 0.0), (0.5, 1.0),
              (0.53, 0.0), (0.72, 0.0), (0.75, 1.0), (0.78, 0.0), (1.0, 0.0)),
    # the upper part only (e.g. bone in CT)
    "high": ((0.0, 0.0), (0.55, 0.0), (0.7, 1.0), (1.0, 1.0)),
}


def _points(points: Iterable[Sequence[float]], width: int, what: str) -> list[tuple[float, ...]]:
    out = []
    try:
        items = list(points)
    except TypeError as exc:
        raise SceneError(f"{what} must be a list of points, got {points!r}") from exc
    if not items:
        raise SceneError(f"{what} needs at least one point")
    for p in items:
        try:
            t = tuple(float(x) for x in p)
        except (TypeError, ValueError) as exc:
            raise SceneError(f"{what}: point {p!r} is not a tuple of {width} numbers") from exc
        if len(t) != width:
            raise SceneError(f"{what}: point {p!r} has {len(t)} numbers, expected {width}")
        if not all(math.isfinite(x) for x in t):
            raise SceneError(f"{what}: point {p!r} is not finite")
        if not all(0.0 <= x <= 1.0 for x in t[1:]):
            raise SceneError(f"{what}: point {p!r}: colour and opacity must lie in [0, 1]")
        out.append(t)
    out.sort(key=lambda t: t[0])
    return out


class TransferFunction:
    """Maps data values to colour and opacity.

    Parameters
    ----------
    colors : list of (value, r, g, b)
        Colour control points in data units; r, g, b in [0, 1].
    opacities : list of (value, alpha)
        Opacity control points in data units; alpha in [0, 1] per voxel step.
    domain : (vmin, vmax), optional
        Range the lookup table spans; defaults to the span of all points.

    Examples
    --------
    >>> tf = TransferFunction(colors=[(0, 0, 0, 0), (1, 1, 1, 1)],
    ...                       opacities=[(0, 0), (0.5, 0.0), (1, 0.2)])
    >>> tf.domain
    (0.0, 1.0)
    >>> tf = TransferFunction.preset("viridis", (0, 255))
    """

    def __init__(self, colors: Iterable[Sequence[float]], opacities: Iterable[Sequence[float]],
                 domain: Sequence[float] | None = None, *, name: str | None = None) -> None:
        self.colors = _points(colors, 4, "transfer function colors")
        self.opacities = _points(opacities, 2, "transfer function opacities")
        if domain is None:
            values = [p[0] for p in self.colors] + [p[0] for p in self.opacities]
            domain = (min(values), max(values))
        try:
            lo, hi = (float(domain[0]), float(domain[1]))
        except (TypeError, ValueError, IndexError) as exc:
            raise SceneError(f"transfer function domain must be (vmin, vmax), got {domain!r}") from exc
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise SceneError(f"transfer function domain must be finite, got {domain!r}")
        if hi <= lo:
            raise SceneError(f"transfer function domain needs vmin < vmax, got ({lo:g}, {hi:g}); "
                             "give a domain or points with different values")
        self.domain = (lo, hi)
        self.name = name

    # -- presets -------------------------------------------------------------
    @staticmethod
    def colormaps() -> list[str]:
        """Names accepted by :meth:`preset`."""
        return sorted(COLORMAPS)

    @classmethod
    def preset(cls, name: str, domain: Any, opacity: str = "ramp",
               max_opacity: float | None = None) -> "TransferFunction":
        """A named colour map over ``domain`` with an opacity shape, or a
        modality preset (``ct-bone``, ``ct-soft-tissue``, ``ct-lung``,
        ``ct-angio``, ``ct-skin``, ``ct-mip``, ``mr-default``, ``mr-brain``,
        ``mr-angio``, ``mr-mip``: :mod:`diaphane.model.presets`).

        ``opacity`` is one of :data:`OPACITY_SHAPES` (``"ramp"``, ``"linear"``,
        ``"flat"``, ``"bands"``, ``"high"``), scaled to ``max_opacity`` per voxel
        step (default 0.15).  A modality preset takes the volume as ``domain``
        (the MR ones need its histogram); ``max_opacity`` rescales its peak.
        """
        from .presets import PRESETS
        if str(name).lower() in PRESETS:
            return PRESETS[str(name).lower()].build(domain, max_opacity)
        max_opacity = 0.15 if max_opacity is None else max_opacity
        domain = getattr(domain, "value_range", domain)
        try:
            lo, hi = float(domain[0]), float(domain[1])
        except (TypeError, ValueError, IndexError) as exc:
            raise SceneError(f"preset domain must be (vmin, vmax), got {domain!r}") from exc
        if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
            raise SceneError(f"preset domain needs finite vmin < vmax, got {domain!r}")
        if opacity not in OPACITY_SHAPES:
            raise SceneError(f"unknown opacity shape {opacity!r}; choose one of {', '.join(OPACITY_SHAPES)}")
        if not 0.0 <= float(max_opacity) <= 1.0:
            raise SceneError(f"max_opacity must lie in [0, 1], got {max_opacity!r}")
        w = hi - lo
        colors = [(lo + x * w, r, g, b) for x, r, g, b in colormap(name)]
        opac = [(lo + x * w, a * float(max_opacity)) for x, a in OPACITY_SHAPES[opacity]]
        return cls(colors, opac, (lo, hi), name=name)

    @classmethod
    def default(cls, domain: Sequence[float]) -> "TransferFunction":
        """The default: grayscale, semi-transparent ramp (at most 0.15 per voxel step)."""
        return cls.preset("grayscale", domain, "ramp", 0.15)

    @classmethod
    def default_for_range(cls, value_range: Sequence[float] | None, what: Any = None) -> "TransferFunction":
        """:meth:`default` over a data set's finite value range (a constant
        volume gets a unit-wide domain); ``what`` names the data in the error
        raised when it has no finite value."""
        lo, hi = value_range if value_range is not None else (math.nan, math.nan)
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise SceneError(f"{what if what is not None else 'the volume'} has no finite value; "
                             "give a transfer function explicitly")
        return cls.default((lo, hi if hi > lo else lo + 1.0))

    @classmethod
    def default_for(cls, volume: Any, modality: str | None = None) -> "TransferFunction":
        """The data-aware default of ``volume`` (a Volume, or a Domain with the
        histogram its driver reduced): background peaks (air, padding, a zero
        background) transparent, a gentle ramp over robust percentiles of the
        rest (:mod:`diaphane.model.defaults`).  What :func:`diaphane.render`
        uses when no transfer function is given."""
        from .defaults import default_transfer_function
        return default_transfer_function(volume, modality)

    # -- evaluation ------------------------------------------------------------
    def __call__(self, values: Any) -> np.ndarray:
        """Colour and opacity (per voxel step) at ``values``: an array ``(..., 4)``."""
        v = np.clip(np.asarray(values, dtype=np.float64), *self.domain)
        c = np.array(self.colors)
        o = np.array(self.opacities)
        out = np.empty(v.shape + (4,), np.float64)
        for i in range(3):
            out[..., i] = np.interp(v, c[:, 0], c[:, i + 1])
        out[..., 3] = np.interp(v, o[:, 0], o[:, 1])
        return out

    def rescaled(self, domain: Sequence[float]) -> "TransferFunction":
        """The same shape moved onto another domain (points scale with it)."""
        lo, hi = self.domain
        nlo, nhi = float(domain[0]), float(domain[1])
        f = (nhi - nlo) / (hi - lo)
        return TransferFunction([(nlo + (v - lo) * f, r, g, b) for v, r, g, b in self.colors],
                                [(nlo + (v - lo) * f, a) for v, a in self.opacities],
                                (nlo, nhi), name=self.name)

    def native(self) -> tuple[list, list, tuple[float, float]]:
        return ([tuple(p) for p in self.colors], [tuple(p) for p in self.opacities], self.domain)

    # -- (de)serialisation -----------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"colors": [list(p) for p in self.colors],
                             "opacities": [list(p) for p in self.opacities],
                             "domain": list(self.domain)}
        if self.name:
            d["name"] = self.name
        return d

    def save(self, path: Any) -> str:
        """Write this transfer function to a JSON file (the viewer reads the same)."""
        from .presets import save_transfer_function
        return save_transfer_function(self, path)

    @classmethod
    def load(cls, path: Any, volume: Any = None) -> "TransferFunction":
        """Read a transfer function file, or a preset file built for ``volume``."""
        from .presets import load_transfer
        return load_transfer(path, volume)[0]

    @classmethod
    def from_dict(cls, d: Any) -> "TransferFunction":
        if not isinstance(d, dict):
            raise SceneError(f"transfer_function must be an object, got {type(d).__name__}")
        unknown = set(d) - {"colors", "opacities", "domain", "name"}
        if unknown:
            raise SceneError(f"transfer_function: unknown field(s) {', '.join(sorted(unknown))}")
        for key in ("colors", "opacities"):
            if key not in d:
                raise SceneError(f"transfer_function: missing field {key!r}")
        return cls(d["colors"], d["opacities"], d.get("domain"), name=d.get("name"))

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, TransferFunction) and self.colors == other.colors
                and self.opacities == other.opacities and self.domain == other.domain)

    def __repr__(self) -> str:
        label = f" {self.name!r}" if self.name else ""
        return (f"<TransferFunction{label} domain=({self.domain[0]:g}, {self.domain[1]:g}) "
                f"{len(self.colors)} colours, {len(self.opacities)} opacities>")

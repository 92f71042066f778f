"""Modality presets: CT transfer functions in Hounsfield units, MR ones over
robust percentiles, and their JSON files.

A :class:`Preset` is a transfer function whose points are either in data units
(``units="value"``: the CT presets, in HU, the same for every scan) or in
percentiles of the volume's foreground (``units="percentile"``: the values
above its background peaks, :mod:`diaphane.model.defaults`; MR intensities
have no absolute scale).  :meth:`Preset.build` turns one into a
:class:`~diaphane.TransferFunction` for a volume (or a driver's domain, whose
histogram is the whole volume's); ``TransferFunction.preset(name, volume)``
does the same by name.  A preset may suggest a render method (``ct-mip``).

Opacities are per voxel step, as everywhere (DESIGN §2).  The viewer and the
command line read and write the same files::

    {"diaphane_preset": 1, "name": "ct-bone", "units": "value", "modality": "CT",
     "colors": [[v, r, g, b], ...], "opacities": [[v, a], ...], "method": null}
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Any

from ..errors import SceneError
from .transfer import TransferFunction, _points

FORMAT_VERSION = 1
UNITS = ("value", "percentile")


@dataclass(frozen=True)
class Preset:
    name: str
    description: str
    units: str
    colors: tuple
    opacities: tuple
    modality: str | None = None
    method: str | None = None

    def __post_init__(self) -> None:
        if self.units not in UNITS:
            raise SceneError(f"preset {self.name!r}: units must be one of {', '.join(UNITS)}, got {self.units!r}")
        object.__setattr__(self, "colors", tuple(_points(self.colors, 4, f"preset {self.name!r} colors")))
        object.__setattr__(self, "opacities", tuple(_points(self.opacities, 2, f"preset {self.name!r} opacities")))
        if self.units == "percentile":
            for p in self.colors + self.opacities:
                if not 0.0 <= p[0] <= 100.0:
                    raise SceneError(f"preset {self.name!r}: percentile {p[0]:g} is outside 0..100")
        if self.method is not None:
            from .methods import method_info
            object.__setattr__(self, "method", method_info(self.method)["name"])

    def build(self, target: Any, max_opacity: float | None = None) -> TransferFunction:
        """The transfer function for ``target``: a Volume or a Domain (value range,
        and for percentile presets its histogram), or a ``(vmin, vmax)`` domain
        (value presets only).  ``max_opacity`` rescales the opacities to that peak."""
        vr = getattr(target, "value_range", None)
        if vr is None:
            try:
                vr = (float(target[0]), float(target[1]))
            except (TypeError, ValueError, IndexError) as exc:
                raise SceneError(f"preset {self.name!r} needs a volume or a (vmin, vmax) domain, "
                                 f"got {target!r}") from exc
        lo, hi = float(vr[0]), float(vr[1])
        hi = hi if hi > lo else lo + 1.0
        to_value = lambda x: x  # noqa: E731
        if self.units == "percentile":
            from .defaults import Analysis, histogram_of
            counts = histogram_of(target)
            if counts is None:
                raise SceneError(f"preset {self.name!r} is over percentiles of the data: give the volume "
                                 "(or a domain with its histogram), not a value range")
            a = Analysis(counts, (lo, hi), getattr(target, "modality", None))
            xs = sorted({p[0] for p in self.colors + self.opacities})
            at = dict(zip(xs, a.foreground_percentiles(xs)))
            to_value = at.__getitem__
        scale = 1.0
        if max_opacity is not None:
            if not 0.0 <= float(max_opacity) <= 1.0:
                raise SceneError(f"max_opacity must lie in [0, 1], got {max_opacity!r}")
            peak = max(a for _, a in self.opacities)
            scale = float(max_opacity) / peak if peak > 0 else 0.0
        colors = [(to_value(x), r, g, b) for x, r, g, b in self.colors]
        opacities = [(to_value(x), min(1.0, a * scale)) for x, a in self.opacities]
        return TransferFunction(colors, opacities, (lo, hi), name=self.name)

    # -- JSON ------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"diaphane_preset": FORMAT_VERSION, "name": self.name, "description": self.description,
                "units": self.units, "modality": self.modality, "method": self.method,
                "colors": [list(p) for p in self.colors], "opacities": [list(p) for p in self.opacities]}

    @classmethod
    def from_dict(cls, d: Any, where: str = "preset") -> "Preset":
        if not isinstance(d, dict):
            raise SceneError(f"{where}: a preset must be a JSON object, got {type(d).__name__}")
        if d.get("diaphane_preset") != FORMAT_VERSION:
            raise SceneError(f"{where}: field 'diaphane_preset' must be {FORMAT_VERSION}, got "
                             f"{d.get('diaphane_preset')!r}")
        known = {"diaphane_preset", "name", "description", "units", "modality", "method", "colors", "opacities"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise SceneError(f"{where}: unknown field(s) {', '.join(unknown)}")
        for key in ("name", "units", "colors", "opacities"):
            if key not in d:
                raise SceneError(f"{where}: missing field {key!r}")
        try:
            return cls(str(d["name"]), str(d.get("description", "")), d["units"], d["colors"], d["opacities"],
                       d.get("modality"), d.get("method"))
        except SceneError as exc:
            raise SceneError(f"{where}: {exc}") from None

    def save(self, path: str | os.PathLike) -> str:
        return _write_json(path, self.to_dict())


def _write_json(path, payload: dict) -> str:
    from .._files import write_atomic
    return write_atomic(path, json.dumps(payload, indent=2) + "\n")


def read_json(path, what: str = "file") -> Any:
    """The JSON value in ``path``; a missing or unreadable file or bad JSON is a
    :class:`SceneError` naming the file (scenes, transfer functions, presets)."""
    p = os.fspath(path)
    try:
        with open(p) as fh:
            return json.load(fh)
    except FileNotFoundError:
        raise SceneError(f"{p}: {what} not found") from None
    except json.JSONDecodeError as exc:
        raise SceneError(f"{p}: not valid JSON ({exc})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{p}: cannot read the {what} ({exc})") from None


def save_transfer_function(tf: TransferFunction, path: str | os.PathLike) -> str:
    """Write a transfer function as ``{"diaphane_transfer_function": 1, ...}``."""
    return _write_json(path, {"diaphane_transfer_function": FORMAT_VERSION, **tf.to_dict()})


def load_transfer(path: str | os.PathLike, target: Any = None,
                  max_opacity: float | None = None) -> tuple[TransferFunction, str | None]:
    """A transfer function file, or a preset file built for ``target``; with the
    method the preset suggests (or None)."""
    p = os.fspath(path)
    d = read_json(p)
    if isinstance(d, dict) and "diaphane_preset" in d:
        preset = Preset.from_dict(d, p)
        if target is None:
            raise SceneError(f"{p}: a preset needs the volume it is for")
        return preset.build(target, max_opacity), preset.method
    if not isinstance(d, dict) or d.get("diaphane_transfer_function") != FORMAT_VERSION:
        raise SceneError(f"{p}: not a diaphane transfer function or preset file (field "
                         f"'diaphane_transfer_function' or 'diaphane_preset' must be {FORMAT_VERSION})")
    body = {k: v for k, v in d.items() if k != "diaphane_transfer_function"}
    try:
        return TransferFunction.from_dict(body), None
    except SceneError as exc:
        raise SceneError(f"{p}: {exc}") from None


_WHITE = (1.0, 1.0, 1.0)

#: every built-in preset, by name
PRESETS: dict[str, Preset] = {p.name: p for p in (
    Preset("ct-bone", "bone surfaces (CT, HU)", "value",
           [(150, 0.55, 0.25, 0.15), (300, 0.95, 0.85, 0.7), (1200, 1.0, 1.0, 0.95), (3000, *_WHITE)],
           [(-1000, 0.0), (150, 0.0), (300, 0.25), (1000, 0.6), (3000, 0.8)], "CT"),
    Preset("ct-soft-tissue", "fat, muscle and organs translucent, bone white (CT, HU)", "value",
           [(-300, 0.6, 0.4, 0.2), (-100, 0.9, 0.8, 0.4), (40, 0.8, 0.3, 0.25), (300, 1.0, 0.95, 0.85),
            (3000, *_WHITE)],
           [(-1000, 0.0), (-300, 0.0), (-100, 0.02), (20, 0.05), (80, 0.12), (150, 0.12), (300, 0.3),
            (3000, 0.5)], "CT"),
    Preset("ct-lung", "lung parenchyma and airways, vessels (CT, HU)", "value",
           [(-950, 0.3, 0.5, 0.9), (-600, 0.9, 0.6, 0.6), (0, 0.9, 0.3, 0.3), (300, *_WHITE)],
           [(-1000, 0.0), (-950, 0.0), (-850, 0.02), (-600, 0.06), (-400, 0.0), (-100, 0.0), (100, 0.25),
            (3000, 0.3)], "CT"),
    Preset("ct-angio", "contrast-filled vessels red, bone faint (CT angiography, HU)", "value",
           [(120, 0.6, 0.05, 0.05), (250, 0.95, 0.2, 0.15), (500, 1.0, 0.6, 0.5), (1500, *_WHITE)],
           [(-1000, 0.0), (120, 0.0), (200, 0.25), (400, 0.45), (700, 0.45), (1500, 0.2)], "CT"),
    Preset("ct-skin", "the skin surface (CT, HU)", "value",
           [(-500, 0.9, 0.65, 0.55), (200, 1.0, 0.8, 0.7), (3000, *_WHITE)],
           [(-1000, 0.0), (-500, 0.0), (-250, 0.4), (3000, 0.6)], "CT"),
    Preset("ct-mip", "maximum intensity projection, window -200..1500 HU", "value",
           [(-200, 0.0, 0.0, 0.0), (1500, *_WHITE)], [(-200, 0.0), (1500, 1.0)], "CT", method="mip"),
    Preset("mr-default", "grayscale ramp over the upper intensities (MR, percentiles)", "percentile",
           [(0, 0.0, 0.0, 0.0), (99.5, *_WHITE)], [(0, 0.0), (40, 0.0), (99, 0.2), (100, 0.2)], "MR"),
    Preset("mr-brain", "brain tissue, warm tones (MR T1, percentiles)", "percentile",
           [(10, 0.3, 0.2, 0.15), (60, 0.8, 0.6, 0.5), (99.5, 1.0, 0.95, 0.9)],
           [(0, 0.0), (30, 0.0), (70, 0.06), (99.5, 0.25), (100, 0.25)], "MR"),
    Preset("mr-angio", "the brightest voxels: vessels in time-of-flight MR (percentiles)", "percentile",
           [(95, 0.6, 0.1, 0.1), (99.9, 1.0, 0.9, 0.8)], [(0, 0.0), (95, 0.0), (99.5, 0.5), (100, 0.6)], "MR"),
    Preset("mr-mip", "maximum intensity projection over robust percentiles (MR)", "percentile",
           [(1, 0.0, 0.0, 0.0), (99.9, *_WHITE)], [(0, 0.0), (100, 1.0)], "MR", method="mip"),
)}


def preset_names() -> list[str]:
    return list(PRESETS)

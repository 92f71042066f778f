"""Scenes: camera, transfer function and render settings, saved as JSON.

A scene file is a JSON object ``{"diaphane_scene": 1, "camera": {...},
"transfer_function": {...}, "settings": {...}}``; every field is validated on
load and an error names the file and the field.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import Any

from .camera import Camera
from .errors import SceneError
from .render import Shading, early_termination_arg, method_info, render
from .transfer import TransferFunction

FORMAT_VERSION = 1

_SETTINGS = {
    "width": int, "height": int, "step": float, "method": str, "shading": (bool, dict),
    "early_termination": (float, int, type(None)), "crop": (list, type(None)), "crop_space": str,
    "background": (list, str),
}


@dataclass
class Scene:
    """Everything but the data needed to render a frame."""

    camera: Camera
    transfer_function: TransferFunction
    width: int = 512
    height: int = 512
    step: float = 0.5
    method: str = "composite"
    shading: Any = False
    early_termination: float | None = 0.99
    crop: Any = None
    crop_space: str = "world"
    background: Any = field(default_factory=lambda: [0.0, 0.0, 0.0])

    def render(self, volume, **overrides):
        kw = dict(width=self.width, height=self.height, step=self.step, method=self.method,
                  shading=self.shading, early_termination=self.early_termination,
                  crop=self.crop, crop_space=self.crop_space)
        kw.update(overrides)
        return render(volume, self.camera, self.transfer_function, **kw)

    def settings(self) -> dict[str, Any]:
        sh = self.shading
        if isinstance(sh, Shading):
            sh = sh.to_dict()
        return {"width": self.width, "height": self.height, "step": self.step, "method": self.method,
                "shading": sh, "early_termination": self.early_termination,
                "crop": [list(self.crop[0]), list(self.crop[1])] if self.crop is not None else None,
                "crop_space": self.crop_space, "background": list(self.background)
                if not isinstance(self.background, str) else self.background}

    def to_dict(self) -> dict[str, Any]:
        return {"diaphane_scene": FORMAT_VERSION, "camera": self.camera.to_dict(),
                "transfer_function": self.transfer_function.to_dict(), "settings": self.settings()}

    def save(self, path: str | os.PathLike) -> str:
        p = os.fspath(path)
        tmp = p + ".part"
        with open(tmp, "w") as fh:
            json.dump(self.to_dict(), fh, indent=2)
            fh.write("\n")
        os.replace(tmp, p)
        return p

    @classmethod
    def from_dict(cls, d: Any, where: str = "scene") -> "Scene":
        try:
            return cls._from_dict(d)
        except SceneError as exc:
            raise SceneError(f"{where}: {exc}") from None
        except TypeError as exc:
            raise SceneError(f"{where}: {exc}") from None

    @classmethod
    def _from_dict(cls, d: Any) -> "Scene":
        if not isinstance(d, dict):
            raise SceneError(f"a scene must be a JSON object, got {type(d).__name__}")
        version = d.get("diaphane_scene")
        if version != FORMAT_VERSION:
            raise SceneError(f"field 'diaphane_scene' must be {FORMAT_VERSION}, got {version!r}")
        unknown = set(d) - {"diaphane_scene", "camera", "transfer_function", "settings"}
        if unknown:
            raise SceneError(f"unknown field(s) {', '.join(sorted(unknown))}")
        for key in ("camera", "transfer_function"):
            if key not in d:
                raise SceneError(f"missing field {key!r}")
        cam = Camera.from_dict(d["camera"])
        tf = TransferFunction.from_dict(d["transfer_function"])
        s = d.get("settings", {})
        if not isinstance(s, dict):
            raise SceneError("field 'settings' must be an object")
        kw: dict[str, Any] = {}
        for key, value in s.items():
            if key not in _SETTINGS:
                raise SceneError(f"settings: unknown field {key!r}")
            types = _SETTINGS[key]
            if isinstance(value, bool) and types in (int, float):
                raise SceneError(f"settings.{key} must be a number, got {value!r}")
            if not isinstance(value, types if isinstance(types, tuple) else (types,)) and not (
                    types is float and isinstance(value, int)):
                raise SceneError(f"settings.{key} has the wrong type: {value!r}")
            kw[key] = value
        if "method" in kw:
            kw["method"] = method_info(kw["method"])["name"]
        if "early_termination" in kw:
            early_termination_arg(kw["early_termination"])
        if isinstance(kw.get("shading"), dict):
            kw["shading"] = Shading(**kw["shading"])
        if kw.get("crop") is not None:
            c = kw["crop"]
            if len(c) != 2 or any(len(x) != 3 for x in c):
                raise SceneError(f"settings.crop must be [[x0, y0, z0], [x1, y1, z1]], got {c!r}")
        for key in ("width", "height"):
            if key in kw and not 0 < kw[key] <= 1 << 14:
                raise SceneError(f"settings.{key} must be in 1..16384, got {kw[key]!r}")
        if "step" in kw and not kw["step"] > 0:
            raise SceneError(f"settings.step must be positive, got {kw['step']!r}")
        return cls(camera=cam, transfer_function=tf, **kw)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Scene":
        p = os.fspath(path)
        try:
            with open(p) as fh:
                d = json.load(fh)
        except FileNotFoundError:
            raise SceneError(f"{p}: scene file not found") from None
        except json.JSONDecodeError as exc:
            raise SceneError(f"{p}: not valid JSON ({exc})") from None
        return cls.from_dict(d, where=p)

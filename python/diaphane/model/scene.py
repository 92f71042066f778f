"""The scene: the one value that describes a frame, and its JSON file.

A :class:`Scene` holds the camera, the transfer function and every render
setting (method, step, shading, early termination, crop, image size, time
step, background, backend).  The API, the drivers, the server and the JSON
files all use it; a driver turns a scene into an image in whatever mode it
runs.  Every field is validated when the scene is made (an error names the
field and the value), so a scene that exists is a scene that renders.

A scene file is a JSON object ``{"diaphane_scene": 1, "camera": {...},
"transfer_function": {...}, "settings": {...}}``; every field is validated on
load and an error names the file and the field.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ..errors import SceneError
from . import orientation
from .camera import Camera
from .channels import ChannelTransfer
from .clip import clip_to_json, clip_value
from .methods import method_info
from .transfer import TransferFunction

FORMAT_VERSION = 1

#: backends a scene may ask for (``auto``: a GPU adapter when one exists;
#: ``gpu-slices``: view-aligned texture slicing; ``projection``: cell projection,
#: what meshes always use)
RENDERERS = ("cpu", "gpu", "gpu-slices", "projection", "auto")

#: largest image, in pixels
MAX_PIXELS = 1 << 28


@dataclass(frozen=True)
class Shading:
    """Blinn–Phong coefficients; the light is a headlight (at the eye)."""

    ambient: float = 0.2
    diffuse: float = 0.7
    specular: float = 0.3
    shininess: float = 20.0

    def __post_init__(self) -> None:
        for name in ("ambient", "diffuse", "specular"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise SceneError(f"shading {name} must be a number >= 0, got {v!r}")
        if not (isinstance(self.shininess, (int, float)) and self.shininess > 0):
            raise SceneError(f"shading shininess must be > 0, got {self.shininess!r}")

    def to_dict(self) -> dict:
        return asdict(self)


def shading_value(shading: Any) -> Shading | None:
    """``True`` / ``False`` / ``None`` / a :class:`Shading` / its dict, as a Shading or None."""
    if shading is None or shading is False:
        return None
    if shading is True:
        return Shading()
    if isinstance(shading, Shading):
        return shading
    if isinstance(shading, dict):
        return Shading(**shading)
    raise SceneError(f"shading must be True, False or a Shading, got {shading!r}")


def shading_arg(shading: Any) -> tuple | None:
    """The coefficients as the renderer takes them: (ambient, diffuse, specular, shininess) or None."""
    s = shading_value(shading)
    if s is None:
        return None
    return (float(s.ambient), float(s.diffuse), float(s.specular), float(s.shininess))


def early_termination_arg(et: Any) -> float | None:
    if et is None or et is False or (isinstance(et, str) and et.lower() == "off"):
        return None
    try:
        v = float(et)
    except (TypeError, ValueError) as exc:
        raise SceneError(f"early_termination must be a number in (0, 1] or None, got {et!r}") from exc
    if not 0.0 < v <= 1.0:
        raise SceneError(f"early_termination must be in (0, 1] (or None to turn it off), got {et!r}")
    return v


def step_arg(step: Any) -> float:
    try:
        v = float(step)
    except (TypeError, ValueError) as exc:
        raise SceneError(f"step must be a number of voxel spacings, got {step!r}") from exc
    if not (math.isfinite(v) and v > 0):
        raise SceneError(f"step must be positive (in units of the smallest voxel spacing), got {step!r}")
    if v < MIN_STEP:
        raise SceneError(f"step {step!r} is too small: at least {MIN_STEP} voxel spacings (finer steps take hours "
                         f"per frame and change nothing visible; a reference render uses 0.05)")
    return v


#: the smallest lattice step accepted, in voxel spacings
MIN_STEP = 1e-3


def check_samples_per_ray(name: str, dims, spacing, step: float) -> None:
    """Refuse a step that would make one ray through the volume's diagonal take
    more samples than the core allows (its ``MAX_SAMPLES_PER_RAY``, which it
    checks itself without naming the volume), naming the volume and its
    spacing: the step counts in the smallest spacing, so one tiny spacing (a
    damaged or misread header, a unit slip) makes every ray long."""
    from .. import _native
    limit = _native.MAX_SAMPLES_PER_RAY
    spacing = [float(s) for s in spacing]
    diag = math.sqrt(sum(((max(int(d), 1) - 1) * s) ** 2 for d, s in zip(dims, spacing)))
    per_ray = diag / (step * min(spacing))
    if per_ray > limit:
        spread = max(spacing) / min(spacing)
        raise SceneError(
            f"{name}: step {step:g} would take {per_ray:.3g} samples per ray (at most {limit:g}): "
            f"the step counts in the smallest voxel spacing, and the spacing {tuple(round(s, 6) for s in spacing)} "
            f"spans {spread:.3g}:1 between axes; check the file's spacing (--spacing overrides it) or give a "
            f"larger step")


def image_size(width: Any, height: Any) -> tuple[int, int]:
    try:
        w, h = int(width), int(height)
    except (TypeError, ValueError) as exc:
        raise SceneError(f"image size must be integers, got {width!r}x{height!r}") from exc
    if w != width or h != height or w <= 0 or h <= 0 or w * h > MAX_PIXELS:
        raise SceneError(f"image size must be positive integers (at most 2**28 pixels), got {width!r}x{height!r}")
    return w, h


def crop_value(crop: Any) -> tuple | None:
    """``((x0, y0, z0), (x1, y1, z1))`` as two float triples, checked."""
    if crop is None:
        return None
    try:
        lo, hi = (tuple(float(v) for v in crop[0]), tuple(float(v) for v in crop[1]))
    except (TypeError, ValueError, IndexError) as exc:
        raise SceneError(f"crop must be ((x0, y0, z0), (x1, y1, z1)), got {crop!r}") from exc
    if len(crop) != 2 or len(lo) != 3 or len(hi) != 3:
        raise SceneError(f"crop must be ((x0, y0, z0), (x1, y1, z1)), got {crop!r}")
    if any(not (math.isfinite(a) and math.isfinite(b)) or b < a for a, b in zip(lo, hi)):
        raise SceneError(f"crop box must be finite with low <= high on each axis, got {crop!r}")
    return lo, hi


def crop_arg(volume: Any, crop: Any, space: str) -> tuple | None:
    """A closed world-space crop box from ``crop`` in world or voxel units of ``volume``."""
    box = crop_value(crop)
    if box is None:
        return None
    lo, hi = box
    if space == "voxel":
        lo = tuple(o + v * s for o, v, s in zip(volume.origin, lo, volume.spacing))
        hi = tuple(o + v * s for o, v, s in zip(volume.origin, hi, volume.spacing))
    elif space != "world":
        raise SceneError(f"crop_space must be 'world' or 'voxel', got {space!r}")
    elif not orientation.is_identity(getattr(volume, "direction", None)):
        lo, hi = _index_frame_box(volume, lo, hi)
    return lo, hi


def _index_frame_box(volume: Any, lo, hi) -> tuple:
    """A world crop box in an oriented volume's index frame: exact when the
    volume's axes are the world's up to flips and permutations, refused otherwise
    (a rotated box is not a box of the index frame)."""
    d = orientation.matrix(volume.direction)
    if not np.array_equal(d, np.round(d)):
        raise SceneError(f"a world-space crop of {volume!r}, whose axes are rotated ("
                         f"{orientation.describe(d)}), is not a box of its grid: give the crop in voxels "
                         "(crop_space='voxel')")
    corners = [orientation.to_index_frame(p, volume.origin, d) for p in (lo, hi)]
    return tuple(map(float, np.minimum(*corners))), tuple(map(float, np.maximum(*corners)))


def _background_value(bg: Any) -> Any:
    from .image import _background
    if isinstance(bg, str):
        _background(bg)
        return bg
    return tuple(_background(bg))


@dataclass(frozen=True)
class Scene:
    """Everything but the data needed to render a frame.

    ``camera`` and ``transfer_function`` may be None: "the data's default"
    (``Camera.fit`` of the volume at the image's aspect; the default transfer
    function over the whole volume's value range), filled in by whatever
    renders the scene (:meth:`resolved`), identically on every rank.
    """

    camera: Camera | None
    transfer_function: TransferFunction | None
    width: int = 512
    height: int = 512
    step: float = 0.5
    method: str = "composite"
    shading: Any = False
    early_termination: float | None = 0.99
    crop: Any = None
    crop_space: str = "world"
    #: ``((point, normal), ...)`` in world space, at most six (:mod:`.clip`)
    clip_planes: Any = ()
    background: Any = field(default=(0.0, 0.0, 0.0))
    time_step: int = 0
    renderer: str = "cpu"
    #: shift each ray's lattice by a per-pixel fraction of a step (DESIGN §6): no wood-grain rings
    jitter: bool = False
    #: composite lattice segments through a pre-integrated table (DESIGN §6; composite only)
    preintegrated: bool = False
    #: meshes: the world length opacity is given per (None: the mesh's median edge length)
    unit_distance: float | None = None
    #: level of the data's pyramid to sample (0: full resolution; DESIGN §6)
    level: int = 0

    def __post_init__(self) -> None:
        if self.camera is not None and not isinstance(self.camera, Camera):
            raise SceneError(f"camera must be a diaphane.Camera, got {type(self.camera).__name__}")
        if isinstance(self.transfer_function, (list, tuple)):
            # one transfer function per channel, as render() takes them
            object.__setattr__(self, "transfer_function", ChannelTransfer(self.transfer_function))
        if self.transfer_function is not None and not isinstance(self.transfer_function,
                                                                 (TransferFunction, ChannelTransfer)):
            raise SceneError(f"tf must be a diaphane.TransferFunction, got {type(self.transfer_function).__name__}")
        w, h = image_size(self.width, self.height)
        info = method_info(self.method)
        sh = shading_value(self.shading)
        set_ = object.__setattr__
        set_(self, "width", w)
        set_(self, "height", h)
        set_(self, "step", step_arg(self.step))
        set_(self, "method", info["name"])
        set_(self, "shading", sh if sh is not None else False)
        set_(self, "early_termination", early_termination_arg(self.early_termination))
        set_(self, "crop", crop_value(self.crop))
        if self.crop_space not in ("world", "voxel"):
            raise SceneError(f"crop_space must be 'world' or 'voxel', got {self.crop_space!r}")
        set_(self, "clip_planes", clip_value(self.clip_planes))
        set_(self, "background", _background_value(self.background))
        if isinstance(self.time_step, bool) or not isinstance(self.time_step, int) or self.time_step < 0:
            raise SceneError(f"time_step must be an integer >= 0, got {self.time_step!r}")
        if self.renderer not in RENDERERS:
            raise SceneError(f"renderer must be one of {', '.join(RENDERERS)}, got {self.renderer!r}")
        for name in ("jitter", "preintegrated"):
            if not isinstance(getattr(self, name), bool):
                raise SceneError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if self.preintegrated and self.method != "composite":
            raise SceneError(f"preintegrated=True needs method='composite' (segments carry colour and opacity), "
                             f"got method={self.method!r}")
        if self.unit_distance is not None:
            try:
                u = float(self.unit_distance)
            except (TypeError, ValueError) as exc:
                raise SceneError(f"unit_distance must be a positive length, got {self.unit_distance!r}") from exc
            if not (math.isfinite(u) and u > 0):
                raise SceneError(f"unit_distance must be a positive length, got {self.unit_distance!r}")
            set_(self, "unit_distance", u)
        if isinstance(self.level, bool) or not isinstance(self.level, int) or self.level < 0:
            raise SceneError(f"level must be an integer >= 0 (0: full resolution), got {self.level!r}")

    # -- derived values ------------------------------------------------------------
    @property
    def size(self) -> tuple[int, int]:
        return self.width, self.height

    @property
    def method_info(self) -> dict:
        return method_info(self.method)

    def replace(self, **changes: Any) -> "Scene":
        """A copy with some fields changed (validated like a new scene)."""
        return dataclasses.replace(self, **changes)

    def resolved(self, domain: Any) -> "Scene":
        """This scene with the data's defaults filled in from ``domain`` (a
        :class:`~diaphane.model.volume.Domain`, or anything with ``bounds`` and
        ``value_range``, and ``histogram`` for the data-aware default): the
        camera that fits it and the default transfer function of its data
        (:meth:`TransferFunction.default_for`)."""
        cam, tf = self.camera, self.transfer_function
        if cam is None:
            cam = Camera.fit(domain, aspect=self.width / self.height)
        if tf is None:
            tf = TransferFunction.default_for(domain)
        if cam is self.camera and tf is self.transfer_function:
            return self
        return self.replace(camera=cam, transfer_function=tf)

    def render(self, volume: Any, **overrides: Any):
        """Render ``volume`` with this scene (``overrides``: fields to change, and
        the backend options of :func:`diaphane.render`)."""
        from ..render import render_scene
        fields = {f.name for f in dataclasses.fields(self)}
        changes = {k: v for k, v in overrides.items() if k in fields}
        options = {k: v for k, v in overrides.items() if k not in fields}
        return render_scene(volume, self.replace(**changes) if changes else self, **options)

    # -- JSON ----------------------------------------------------------------------
    def settings(self) -> dict[str, Any]:
        sh = self.shading.to_dict() if isinstance(self.shading, Shading) else self.shading
        return {"width": self.width, "height": self.height, "step": self.step, "method": self.method,
                "shading": sh, "early_termination": self.early_termination,
                "crop": [list(self.crop[0]), list(self.crop[1])] if self.crop is not None else None,
                "crop_space": self.crop_space, "clip_planes": clip_to_json(self.clip_planes),
                "background": self.background if isinstance(self.background, str) else list(self.background),
                "time_step": self.time_step, "renderer": self.renderer, "jitter": self.jitter,
                "preintegrated": self.preintegrated, "unit_distance": self.unit_distance,
                **({"level": self.level} if self.level else {})}

    def to_dict(self) -> dict[str, Any]:
        """The scene file's object (camera and transfer function must be set)."""
        if self.camera is None or self.transfer_function is None:
            raise SceneError("a scene needs a camera and a transfer function to be saved; resolve it first")
        return {"diaphane_scene": FORMAT_VERSION, "camera": self.camera.to_dict(),
                "transfer_function": self.transfer_function.to_dict(), "settings": self.settings()}

    def key(self) -> dict[str, Any]:
        """A plain, comparable description (what ranks compare to agree on a frame)."""
        return {"camera": None if self.camera is None else self.camera.to_dict(),
                "tf": None if self.transfer_function is None else self.transfer_function.to_dict(),
                **self.settings()}

    def save(self, path: str | os.PathLike) -> str:
        from .._files import write_atomic
        return write_atomic(path, json.dumps(self.to_dict(), indent=2) + "\n")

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
        t = d["transfer_function"]
        tf = ChannelTransfer.from_dict(t) if isinstance(t, dict) and "channels" in t else \
            TransferFunction.from_dict(t)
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
        from .presets import read_json
        p = os.fspath(path)
        return cls.from_dict(read_json(p, "scene file"), where=p)


_SETTINGS = {
    "width": int, "height": int, "step": float, "method": str, "shading": (bool, dict),
    "early_termination": (float, int, type(None)), "crop": (list, type(None)), "crop_space": str, "clip_planes": list,
    "background": (list, str), "time_step": int, "renderer": str, "jitter": bool, "preintegrated": bool,
    "unit_distance": (float, int, type(None)), "level": int,
}

"""The viewer's controls beyond camera, transfer-function points and settings:
clip planes, presets, whole scenes loaded from a file, frame sizes capped by
the server's maximum, and what the viewer is told of the data's orientation.

:meth:`~.state.ViewState.apply` hands the message types it does not know to
:func:`apply_more`; each returns the new state and whether the view is moving
(frames stay coarse until it stops).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from ..errors import SceneError
from ..model.clip import clip_to_json, clip_value
from ..model import orientation, presets
from ..model.colormaps import COLORMAPS
from ..model.scene import Scene
from ..model.transfer import OPACITY_SHAPES, TransferFunction

#: the longest side of a frame unless ``serve --max-size`` says otherwise
MAX_SIZE = 2048

#: readers whose world space is RAS+ (DESIGN §6: +x right, +y anterior, +z superior;
#: DICOM's and ITK's LPS converted by the readers)
ANATOMICAL_FORMATS = ("nifti", "dicom", "metaimage")

#: message types whose change every viewer must see (a preset or a loaded scene
#: replaces what the editors show)
ECHOED = ("preset", "scene")


def fit_size(width: int, height: int, max_size: int) -> tuple[int, int]:
    """``width`` x ``height`` scaled down, aspect kept, so that the long side is
    at most ``max_size``."""
    w, h = int(width), int(height)
    long = max(w, h)
    if long <= max_size:
        return w, h
    f = max_size / long
    return max(16, int(round(w * f))), max(16, int(round(h * f)))


def message_tf(msg: dict, current: TransferFunction) -> TransferFunction:
    """The transfer function of a ``tf`` message with explicit colour points (a
    loaded file, a modality preset) in data units."""
    name = msg.get("name") or msg.get("colormap") or current.name
    return TransferFunction(msg["colors"], msg["opacities"], msg["domain"], name=name)


def preset_names() -> list[str]:
    """The presets the viewer's menu offers: the opacity shapes of
    :meth:`TransferFunction.preset` (with the chosen colour map), then the
    modality presets (:mod:`diaphane.model.presets`)."""
    return list(OPACITY_SHAPES) + [n for n in presets.preset_names() if n not in OPACITY_SHAPES]


def preset_tf(name: str, cmap: str | None, current: TransferFunction, domain: Any) -> TransferFunction:
    """The transfer function of preset ``name`` for the viewer's data: an opacity
    shape over the current domain with colour map ``cmap``, or a modality preset
    built for ``domain``."""
    if name in OPACITY_SHAPES:
        cm = cmap or current.name or "grayscale"
        if cm not in COLORMAPS:
            raise SceneError(f"preset: unknown colour map {cm!r}; choose one of {', '.join(COLORMAPS)}")
        tf = TransferFunction.preset(cm, current.domain, name, 0.15)
        return TransferFunction(tf.colors, tf.opacities, tf.domain, name=cm)
    if name not in preset_names():
        raise SceneError(f"unknown preset {name!r}; choose one of {', '.join(preset_names())}")
    return TransferFunction.preset(name, domain)


def loaded_scene(data: Any, current: Scene, n_steps: int) -> Scene:
    """A scene file's object as the viewer shows it: everything from the file
    (validated as the CLI validates it), at the view's own size."""
    scene = Scene.from_dict(data, where="scene file")
    if scene.time_step >= n_steps:
        raise SceneError(f"scene file: time_step {scene.time_step} out of range (0..{n_steps - 1})")
    return scene.replace(width=current.width, height=current.height)


def apply_more(state, msg: dict, n_steps: int, domain: Any = None):
    """The state after a ``clip``, ``preset`` (a name or a preset file) or ``scene``
    message (others change nothing)."""
    kind = msg["type"]
    seq = msg.get("seq", state.seq)
    s = state.scene
    if kind == "clip":
        planes = clip_value([(p[:3], p[3:]) for p in msg["planes"]])
        return replace(state, scene=s.replace(clip_planes=planes), seq=seq), msg.get("interacting", False)
    if kind == "preset":
        if "file" in msg:  # a preset file's object, built for the data as --preset FILE.json builds it
            preset = presets.Preset.from_dict(msg["file"], "preset file")
            tf, method = preset.build(domain), preset.method
        else:
            tf = preset_tf(msg["name"], msg.get("colormap"), s.transfer_function, domain)
            method = getattr(presets.PRESETS.get(msg["name"]), "method", None)  # ct-mip, mr-mip
        return replace(state, scene=s.replace(transfer_function=tf, method=method or s.method), seq=seq), False
    if kind == "scene":
        return replace(state, scene=loaded_scene(msg["scene"], s, n_steps), seq=seq), False
    return state, False


def exported(scene: Scene, what: str) -> dict:
    """The object of a scene or transfer-function file of ``scene``, as the
    command line reads it (``--scene``, ``--preset FILE.json``)."""
    if what == "scene":
        return scene.to_dict()
    return {"diaphane_transfer_function": presets.FORMAT_VERSION, **scene.transfer_function.to_dict()}


def state_extras(state) -> dict:
    """What the viewer's state message says beyond :meth:`ViewState.to_dict`'s
    original fields: the colour points (in data units), the clip planes and the
    largest frame."""
    tf = state.scene.transfer_function
    return {"colors": [list(p) for p in tf.colors], "clip_planes": clip_to_json(state.scene.clip_planes),
            "max_size": state.max_size}


def orientation_info(domain: Any, source: Any = None) -> dict:
    """The data's orientation for the viewer: the world directions of the index
    axes and whether world space is anatomical (RAS+, so that the axes get the
    labels R/L, A/P, S/I), with the length unit."""
    direction = getattr(domain, "direction", None) or getattr(source, "direction", None)
    rows = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]] if direction is None else \
        [[float(v) for v in row] for row in direction]
    fmt = getattr(source, "format", None)
    if fmt == "series":
        fmt = getattr(source.steps[0][0], "format", None)
    anatomical = fmt in ANATOMICAL_FORMATS
    return {"anatomical": anatomical, "direction": rows, "space": "RAS" if anatomical else None,
            "units": "mm" if anatomical else "", "axes": orientation.describe(rows) if anatomical else None}

"""What the viewer controls: a :class:`~diaphane.Scene` and the viewer's own
fields (codec, JPEG quality, interaction scale, playback), changed by the
validated control messages of :mod:`.protocol`.

The server keeps the latest state (changes coalesce: the latest camera wins);
each change gets the sequence number of the message that made it, which the
frames rendered from it carry back in their header.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from ..errors import SceneError
from ..model.camera import Camera
from ..model.colormaps import COLORMAPS, colormap
from ..model.methods import method_info
from ..model.scene import Scene
from ..model.transfer import TransferFunction
from .controls import MAX_SIZE, apply_more, fit_size, message_tf, orientation_info, preset_names, state_extras


def viewer_tf(name: str, opacities, domain) -> TransferFunction:
    """The transfer function the viewer's editor describes: a colour map over
    ``domain`` and opacity points in data units."""
    lo, hi = (float(domain[0]), float(domain[1]))
    colors = [(lo + x * (hi - lo), r, g, b) for x, r, g, b in colormap(name)]
    return TransferFunction(colors, [tuple(p) for p in opacities], (lo, hi), name=name)


@dataclass(frozen=True)
class ViewState:
    """The scene the viewer shows, and how it is shown."""

    scene: Scene
    jpeg_quality: int = 85
    interaction_scale: float = 0.5
    codec: str = "auto"
    playing: bool = False
    fps: float = 10.0
    loop: bool = True
    refine: bool = True
    #: frames per second to hold while the view moves (coarser pyramid levels when needed)
    interaction_fps: float = 15.0
    seq: int = 0
    #: the longest side of a frame (``serve --max-size``)
    max_size: int = MAX_SIZE

    # -- the scene's fields, as the viewer names them ------------------------------------
    @property
    def camera(self) -> Camera:
        return self.scene.camera

    def transfer_function(self) -> TransferFunction:
        return self.scene.transfer_function

    @property
    def colormap(self) -> str:
        return self.scene.transfer_function.name or "grayscale"

    @property
    def step(self) -> float:
        return self.scene.step

    @property
    def method(self) -> str:
        return self.scene.method

    @property
    def background(self):
        return self.scene.background

    @property
    def size(self) -> tuple[int, int]:
        return self.scene.size

    @property
    def time(self) -> int:
        return self.scene.time_step

    def to_dict(self) -> dict:
        s, tf = self.scene, self.scene.transfer_function
        return {"camera": s.camera.to_dict(), "colormap": self.colormap,
                "opacities": [list(p) for p in tf.opacities], "domain": list(tf.domain), "method": s.method,
                "shading": bool(s.shading), "jitter": s.jitter, "preintegrated": s.preintegrated,
                "step": s.step, "jpeg_quality": self.jpeg_quality,
                "interaction_scale": self.interaction_scale, "codec": self.codec, "size": list(s.size),
                "background": list(s.background) if not isinstance(s.background, str) else s.background,
                "time": s.time_step, "playing": self.playing, "fps": self.fps, "loop": self.loop,
                "refine": self.refine, "interaction_fps": self.interaction_fps,
                "early_termination": s.early_termination, **state_extras(self)}

    # -- control messages -----------------------------------------------------------------
    def apply(self, msg: dict, n_steps: int, domain: Any = None) -> tuple["ViewState", bool]:
        """The state after one validated control message, and whether it is an
        interaction (the view is moving: frames are coarse until it stops)."""
        kind = msg["type"]
        seq = msg.get("seq", self.seq)
        s = self.scene
        interacting = False
        if kind == "camera":
            proj = msg.get("projection", s.camera.projection)
            kw = dict(position=tuple(msg["position"]), focal_point=tuple(msg["focal_point"]),
                      view_up=tuple(msg["view_up"]), projection=proj)
            if proj == "orthographic":
                kw["view_height"] = msg.get("view_height", s.camera.view_height or 1.0)
            else:
                kw["fov"] = msg.get("fov", s.camera.fov)
            new = replace(self, scene=s.replace(camera=Camera(**kw)), seq=seq)
            interacting = msg.get("interacting", True)
        elif kind == "tf":
            tf = message_tf(msg, s.transfer_function) if "colors" in msg else \
                viewer_tf(msg["colormap"], msg["opacities"], msg["domain"])
            new = replace(self, scene=s.replace(transfer_function=tf), seq=seq)
            interacting = True
        elif kind == "settings":
            fields = {k: v for k, v in msg.items() if k not in ("type", "seq")}
            scene_kw = {}
            for key in ("method", "step"):
                if key in fields:
                    scene_kw[key] = fields.pop(key)
            if "method" in scene_kw:
                method_info(scene_kw["method"])
            for key in ("shading", "jitter", "preintegrated"):
                if key in fields:
                    scene_kw[key] = bool(fields.pop(key))
            if scene_kw.get("method", "composite") != "composite" and "preintegrated" not in scene_kw:
                # pre-integration composites segments: a projection turns it off (the echo says so)
                scene_kw["preintegrated"] = False
            if "size" in fields:
                w, h = fit_size(*fields.pop("size"), self.max_size)
                scene_kw.update(width=w, height=h)
                interacting = True
            if "background" in fields:
                scene_kw["background"] = tuple(fields.pop("background"))
            new = replace(self, scene=s.replace(**scene_kw) if scene_kw else s, seq=seq, **fields)
        elif kind == "time":
            t = int(msg["step"])
            if not 0 <= t < n_steps:
                raise SceneError(f"time step {t} out of range (0..{n_steps - 1})")
            new = replace(self, scene=s.replace(time_step=t), seq=seq)
        elif kind == "play":
            new = replace(self, playing=msg["playing"], fps=msg.get("fps", self.fps), loop=msg.get("loop", self.loop),
                          seq=seq)
        else:
            return apply_more(self, msg, n_steps, domain)
        return new, interacting


#: the viewer's background: a dark blue-grey, so that black structure shows
VIEWER_BACKGROUND = (0.05, 0.06, 0.08)


def default_view(domain: Any, size=(512, 512)) -> Scene:
    """The viewer's first scene: the fitted view of ``domain`` with a viridis ramp
    over its value range, on the viewer's background."""
    lo, hi = domain.value_range
    if not hi > lo:
        hi = lo + 1.0
    cam = Camera.fit(domain, aspect=size[0] / size[1])
    op = [[lo, 0.0], [lo + 0.1 * (hi - lo), 0.0], [hi, 0.15]]
    return Scene(cam, viewer_tf("viridis", op, (lo, hi)), int(size[0]), int(size[1]), background=VIEWER_BACKGROUND)


def initial_state(domain: Any, size=(512, 512), scene: Scene | None = None) -> ViewState:
    """The state a viewer starts from: ``scene`` when given (the data's defaults
    filled in), else :func:`default_view`."""
    return ViewState(scene=default_view(domain, size) if scene is None else scene.resolved(domain))


def domain_info(domain: Any, histogram=None, source: Any = None) -> dict:
    """What the viewer is told of the data when it connects (``source``, the
    input the domain was read from, tells whether its world space is anatomical)."""
    lo, hi = domain.value_range
    d = {"dims": list(domain.dims), "spacing": list(domain.spacing), "origin": list(domain.origin),
         "bounds": [list(b) for b in domain.bounds], "value_range": [lo, hi],
         "colormaps": {k: [list(p) for p in v] for k, v in COLORMAPS.items()},
         "name": getattr(domain, "name", None) or "volume", "orientation": orientation_info(domain, source),
         "presets": preset_names()}
    if histogram is not None:
        d["histogram"] = [int(x) for x in histogram]
    return d

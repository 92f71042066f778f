"""Engines render one view state into encoded pieces: locally, or with all the
ranks of an MPI run (sort-last, each rank compressing its own piece, or
sort-first, the console compressing the assembled frame)."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from .._optional import require
from ..camera import Camera
from ..colormaps import colormap
from ..errors import SceneError
from ..image import Image
from ..render import method_info, render
from ..transfer import TransferFunction
from ..volume import Volume


@dataclass
class ViewState:
    """Everything the client controls; the server keeps the latest (changes coalesce)."""

    camera: Camera
    colormap: str
    opacities: list
    domain: tuple[float, float]
    method: str = "composite"
    shading: bool = False
    step: float = 0.5
    jpeg_quality: int = 85
    interaction_scale: float = 0.5
    codec: str = "auto"
    size: tuple[int, int] = (512, 512)
    background: tuple[float, float, float] = (0.05, 0.06, 0.08)
    time: int = 0
    playing: bool = False
    fps: float = 10.0
    refine: bool = True
    early_termination: float | None = 0.99
    seq: int = 0

    def transfer_function(self) -> TransferFunction:
        lo, hi = self.domain
        colors = [(lo + x * (hi - lo), r, g, b) for x, r, g, b in colormap(self.colormap)]
        return TransferFunction(colors, [tuple(p) for p in self.opacities], (lo, hi), name=self.colormap)

    def to_dict(self) -> dict:
        return {"camera": self.camera.to_dict(), "colormap": self.colormap, "opacities": self.opacities,
                "domain": list(self.domain), "method": self.method, "shading": self.shading, "step": self.step,
                "jpeg_quality": self.jpeg_quality, "interaction_scale": self.interaction_scale,
                "codec": self.codec, "size": list(self.size), "background": list(self.background),
                "time": self.time, "playing": self.playing, "fps": self.fps, "refine": self.refine,
                "early_termination": self.early_termination}


def encode(rgb: np.ndarray, codec: str, quality: int) -> bytes:
    """8-bit RGB rows to bytes: JPEG (simplejpeg, 4:2:0), PNG, or raw RGB."""
    if codec == "jpeg":
        simplejpeg = require("simplejpeg")
        return simplejpeg.encode_jpeg(np.ascontiguousarray(rgb), quality=int(quality), colorspace="RGB",
                                      colorsubsampling="420", fastdct=True)
    if codec == "png":
        from .. import _native
        return _native.encode_png(np.ascontiguousarray(rgb), True)
    if codec == "raw":
        return np.ascontiguousarray(rgb).tobytes()
    raise SceneError(f"unknown codec {codec!r}")


@dataclass
class Piece:
    rect: tuple[int, int, int, int]
    codec: str
    data: bytes


@dataclass
class Rendered:
    pieces: list[Piece]
    size: tuple[int, int]
    render_ms: float
    composite_ms: float
    encode_ms: float
    time_step: int
    image: Image | None = None


class StepCache:
    """Volumes of a series' steps, loaded ahead of the one shown by a prefetch
    thread (at most ``ahead`` steps beyond the current one are held)."""

    def __init__(self, series, ahead: int = 3) -> None:
        self.series, self.ahead = series, ahead
        self.vols: dict[int, Volume] = {}
        self.current = 0
        self.cond = threading.Condition()
        self.thread = threading.Thread(target=self._run, daemon=True, name="steps")
        self.thread.start()

    def _run(self) -> None:
        while True:
            with self.cond:
                want = [t % self.series.n_steps for t in range(self.current, self.current + self.ahead + 1)]
                missing = [t for t in want if t not in self.vols]
                for t in list(self.vols):
                    if t not in want:
                        del self.vols[t]
                if not missing:
                    self.cond.wait(0.2)
                    continue
                t = missing[0]
            arr = np.ascontiguousarray(self.series.read(None, t))
            vol = Volume(arr, self.series.spacing, self.series.origin, name=f"step {t}")
            with self.cond:
                self.vols[t] = vol
                self.cond.notify_all()

    def ready(self, t: int) -> bool:
        with self.cond:
            return t in self.vols

    def get(self, t: int, wait: float = 30.0) -> Volume:
        with self.cond:
            self.current = t
            self.cond.notify_all()
            deadline = time.monotonic() + wait
            while t not in self.vols:
                if time.monotonic() > deadline:
                    raise SceneError(f"time step {t} could not be loaded in {wait:g} s")
                self.cond.wait(0.1)
            return self.vols[t]


class LocalEngine:
    """Renders in this process (all cores)."""

    def __init__(self, volume: Volume | None = None, series: Any = None, threads: int | None = None) -> None:
        if (volume is None) == (series is None):
            raise SceneError("give a volume or a series")
        self.volume, self.series, self.threads = volume, series, threads
        self.steps = StepCache(series) if series is not None else None
        self.n_steps = series.n_steps if series is not None else 1

    def volume_at(self, t: int) -> Volume:
        return self.volume if self.steps is None else self.steps.get(t)

    def ready(self, t: int) -> bool:
        return self.steps is None or self.steps.ready(t)

    def render(self, state: ViewState, width: int, height: int, codec: str) -> Rendered:
        t0 = time.perf_counter()
        vol = self.volume_at(state.time)
        img = render(vol, state.camera, state.transfer_function(), width, height, step=state.step,
                     method=state.method, shading=state.shading, early_termination=state.early_termination,
                     threads=self.threads)
        t1 = time.perf_counter()
        rgb = img.to_uint8(state.background)
        data = encode(rgb, codec, state.jpeg_quality)
        t2 = time.perf_counter()
        return Rendered([Piece((0, 0, width, height), codec, data)], (width, height), (t1 - t0) * 1e3, 0.0,
                        (t2 - t1) * 1e3, state.time, img)

    def close(self) -> None:
        pass


def validate_state(state: ViewState, n_steps: int) -> None:
    """Checks that depend on the data or the registries (the schema checked the rest)."""
    method_info(state.method)
    colormap(state.colormap)
    if not 0 <= state.time < n_steps:
        raise SceneError(f"time step {state.time} out of range (0..{n_steps - 1})")
    state.transfer_function()
    replace(state)

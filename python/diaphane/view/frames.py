"""Between the viewer's state and a driver: the source of scenes the render
thread feeds the driver, and the encoder of the pieces it sends.

The source hands out the latest state's scene — at reduced resolution while
the view moves (coarse JPEG frames), and from a coarser level of the data's
pyramid when that is what holds the interaction frame rate
(:class:`LevelChooser`), then once more at full resolution and level 0,
losslessly, when it has been still for ``idle`` seconds (progressive
refinement) — and advances the time step at the playback rate, looping.
Each scene is tagged with the control sequence number it reflects and the
codec its pieces get, so that every rank encoding a piece knows how.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..drivers.base import STOP, Source
from ..model.image import Image
from ..model.scene import Scene


@dataclass(frozen=True)
class FrameTag:
    """What a frame carries besides its scene."""

    seq: int
    level: int          # 0: coarse (moving), 1: full resolution, 2: a snapshot at a chosen size
    codec: str
    quality: int
    to: Any = None      # a snapshot's recipient (see Server.request_snapshot)


def encode_rgb(rgb: np.ndarray, codec: str, quality: int) -> bytes:
    """8-bit RGB rows to bytes in a codec of :data:`diaphane.transport.codecs.CODECS`."""
    from ..transport.codecs import encode
    return encode(codec, rgb, quality=quality)


def encode_piece(image: Image, scene: Scene, tag: FrameTag) -> bytes:
    """A finished piece over the scene's background, in the tag's codec (the
    driver's encoder: it runs on the rank that owns the piece)."""
    return encode_rgb(image.to_uint8(scene.background), tag.codec, tag.quality)


class LevelChooser:
    """The pyramid level of each moving frame: the finest whose frame time,
    measured (an average of the last frames at that level) or predicted from a
    measured level (a level has half the samples per ray of the one below it),
    fits the frame time of the target rate."""

    def __init__(self, count: int) -> None:
        self.count = max(1, int(count))
        self.seconds: dict[int, float] = {}

    def observe(self, level: int, seconds: float) -> None:
        old = self.seconds.get(level)
        self.seconds[level] = seconds if old is None else 0.5 * (old + seconds)

    def predict(self, level: int) -> float | None:
        if level in self.seconds:
            return self.seconds[level]
        if not self.seconds:
            return None
        j = min(self.seconds, key=lambda k: abs(k - level))
        return self.seconds[j] * 2.0 ** (j - level)

    def choose(self, fps: float) -> int:
        if self.count == 1:
            return 0
        budget = 1.0 / fps
        for k in range(self.count):
            t = self.predict(k)
            if t is None:
                return min(1, self.count - 1)  # nothing measured yet: one level down
            if t <= budget:
                return k
        return self.count - 1


class ViewerSource(Source):
    """The scenes a viewer's state asks for, as the render thread's driver pulls them."""

    def __init__(self, server, idle: float = 0.15) -> None:
        self.server = server
        self.idle = idle
        self.done_version = -1
        self.refined = True
        self.last_advance = time.monotonic()
        self.last_tag: FrameTag | None = None
        self.playing_from: int | None = None
        self.levels = LevelChooser(getattr(server.driver, "level_count", 1))
        #: (when, level) of the moving frame handed out last, until the driver asks again
        self._handed: tuple[float, int] | None = None

    def next(self):
        srv = self.server
        if srv.stop.is_set():
            return STOP
        if self._handed is not None:  # the driver finished the last moving frame: time it
            self.levels.observe(self._handed[1], time.monotonic() - self._handed[0])
            self._handed = None
        snap = srv.next_snapshot()
        if snap is not None:
            scene, self.last_tag = snap
            return scene
        n_steps = srv.n_steps
        with srv.lock:
            st, version = srv.state, srv.version
            moving = time.monotonic() - srv.last_change < self.idle
        now = time.monotonic()
        if st.playing and n_steps > 1 and now - self.last_advance >= 1.0 / st.fps:
            nxt = st.time + 1
            if nxt >= n_steps and not st.loop:
                srv.set_playing(False)
            elif srv.ready(nxt % n_steps):
                srv.advance(nxt % n_steps)
                self.last_advance = now
                with srv.lock:
                    st, version = srv.state, srv.version
            else:
                srv.stats["stalls"] += 1
                srv.status(f"playback waits for time step {nxt % n_steps} (cannot keep up at {st.fps:g} frames/s)")
                self.last_advance = now
        if version == self.done_version and (self.refined or moving or not st.refine):
            return None
        interactive = moving and st.refine
        scene = st.scene
        codec = st.codec if st.codec != "auto" else ("jpeg" if interactive else "png")
        quality, s = st.jpeg_quality, st.interaction_scale
        adaptive = getattr(srv, "adaptive", None)
        if interactive and adaptive is not None:  # --target-fps: the link and the encoders decide
            choice = adaptive.choose(scene.size, srv.link())
            codec, quality, s = choice.codec, choice.quality, choice.scale
        if interactive:
            scene = scene.replace(width=max(16, int(round(scene.width * s))),
                                  height=max(16, int(round(scene.height * s))),
                                  level=self.levels.choose(st.interaction_fps))
            self._handed = (time.monotonic(), scene.level)
        self.last_tag = FrameTag(st.seq, 0 if interactive else 1, codec, quality)
        self.done_version, self.refined = version, not interactive
        return scene

    def tag(self, scene: Scene) -> Any:
        return self.last_tag

    def ahead(self, k: int) -> int | None:
        st, n = self.server.state, self.server.n_steps
        if not st.playing or n <= 1:
            return None
        t = st.time + k
        return t % n if st.loop or t < n else None

"""Adaptive quality (``diaphane serve --target-fps F``): while the view moves,
choose the codec, the JPEG quality and the interaction resolution that hold F
frames per second over the link as it is measured; when it is still, the
lossless refinement is sent as always (:class:`~.frames.ViewerSource`).

The frame rate a viewer sees is bounded by the slower of two stages that run
side by side (the job renders frame k+1 while frame k travels):

* the job: render + composite + encode, in seconds per pixel (learned from
  every published frame's stage times; encode per codec), times the pixels of
  the candidate resolution;
* the link: the candidate's bytes over the measured throughput of the slowest
  viewer that is not stalled (:meth:`~.hub.Hub.link`, or the relay's report);
  the bytes per pixel are learned per codec (JPEG: a factor over a fixed
  relative size per quality, so one JPEG frame teaches every quality).

Among the candidates (resolution scale × codec/quality) whose predicted rate
reaches the target with some headroom (:data:`HEADROOM`), the one that keeps the most of the picture wins (its
score: the pixel fraction times a fidelity weight per codec and quality); when
none does, the fastest.  Priors before the first frames are the measurements
in shared/NOTES.md (JPEG ~1.6 ms and PNG ~28 ms per megapixel here).
"""

from __future__ import annotations

from dataclasses import dataclass

#: resolution scales tried while moving (of each side)
SCALES = (1.0, 0.75, 0.5, 0.35, 0.25)
#: (codec, JPEG quality, fidelity weight) tried while moving, best first
CHOICES = (("png", 0, 1.0), ("jpeg", 90, 0.95), ("jpeg", 80, 0.9), ("jpeg", 70, 0.85), ("jpeg", 55, 0.75),
           ("jpeg", 40, 0.6))
#: a JPEG's size relative to its size at quality 80 (typical of libjpeg-turbo on rendered frames)
JPEG_RELATIVE = {90: 1.45, 80: 1.0, 70: 0.82, 55: 0.66, 40: 0.55}
PRIOR_BYTES_PER_PIXEL = {"png": 1.0, "jpeg": 0.25, "raw": 3.0}
PRIOR_ENCODE_PER_PIXEL = {"png": 28e-9, "jpeg": 1.6e-9, "raw": 0.3e-9}
PRIOR_RENDER_PER_PIXEL = 200e-9
#: a choice must be predicted to beat the target by this factor: frame sizes vary from
#: frame to frame (the view turns, the viewer's data level changes) and a choice right
#: at the limit overshoots the link half of the time
HEADROOM = 1.15


def _relative(codec: str, quality: int) -> float:
    if codec != "jpeg":
        return 1.0
    qs = sorted(JPEG_RELATIVE)
    q = min(max(quality, qs[0]), qs[-1])
    for a, b in zip(qs, qs[1:]):  # linear between the table's qualities
        if a <= q <= b:
            return JPEG_RELATIVE[a] + (JPEG_RELATIVE[b] - JPEG_RELATIVE[a]) * (q - a) / (b - a)
    return JPEG_RELATIVE[q]


@dataclass
class Choice:
    codec: str
    quality: int
    scale: float
    predicted_fps: float


class Adaptive:
    """Chooses how moving frames are sent to hold ``target_fps``."""

    def __init__(self, target_fps: float, weight: float = 0.3) -> None:
        if not target_fps > 0:
            raise ValueError(f"--target-fps must be positive, got {target_fps}")
        self.target = float(target_fps)
        self.w = weight
        self.bytes_per_pixel = dict(PRIOR_BYTES_PER_PIXEL)   # JPEG: at quality 80
        self.encode_per_pixel = dict(PRIOR_ENCODE_PER_PIXEL)
        self.render_per_pixel = PRIOR_RENDER_PER_PIXEL
        self.seen: set[str] = set()
        self.last: Choice | None = None

    def _ema(self, old: float, new: float, first: bool) -> float:
        return new if first else (1 - self.w) * old + self.w * new

    def observe(self, frame, nbytes: int) -> None:
        """Learn from a published frame (its tag, size, stage seconds and bytes)."""
        tag = frame.tag
        codec = getattr(tag, "codec", None)
        if codec not in self.bytes_per_pixel:
            return
        px = frame.scene.width * frame.scene.height
        st = frame.stage_seconds
        first = codec not in self.seen
        self.bytes_per_pixel[codec] = self._ema(self.bytes_per_pixel[codec],
                                                nbytes / px / _relative(codec, tag.quality), first)
        self.encode_per_pixel[codec] = self._ema(self.encode_per_pixel[codec], st.get("encode", 0.0) / px, first)
        job = (st.get("render", 0.0) + st.get("composite", 0.0)) / px
        self.render_per_pixel = self._ema(self.render_per_pixel, job, not self.seen)
        self.seen.add(codec)

    def predict(self, size: tuple[int, int], codec: str, quality: int, scale: float,
                link_bytes_per_s: float | None) -> float:
        """Frames per second a viewer would see with this choice."""
        px = max(16, int(size[0] * scale)) * max(16, int(size[1] * scale))
        job = px * (self.render_per_pixel + self.encode_per_pixel[codec])
        link = 0.0
        if link_bytes_per_s:
            link = px * self.bytes_per_pixel[codec] * _relative(codec, quality) / link_bytes_per_s
        slowest = max(job, link)
        return 1.0 / slowest if slowest > 0 else float("inf")

    def choose(self, size: tuple[int, int], link: dict | None) -> Choice:
        """The best choice for moving frames of a ``size`` view over ``link``."""
        rate = (link or {}).get("bytes_per_s")
        best, fastest = None, None
        for scale in SCALES:
            for codec, quality, fidelity in CHOICES:
                fps = self.predict(size, codec, quality, scale, rate)
                c = Choice(codec, quality or 85, scale, fps)
                score = scale * scale * fidelity
                if fps >= self.target * HEADROOM and (best is None or score > best[0]):
                    best = (score, c)
                if fastest is None or fps > fastest.predicted_fps:
                    fastest = c
        self.last = best[1] if best is not None else fastest
        return self.last


__all__ = ["Adaptive", "Choice"]

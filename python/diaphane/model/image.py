"""Rendered images: premultiplied RGBA float32 plus, for projections, the value.

``Image.rgba`` is premultiplied (DESIGN §2); the background is applied once, by
:meth:`Image.over`, :meth:`Image.to_uint8` or :meth:`Image.save` (black unless
told otherwise).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from ..errors import SceneError


def _background(bg: Any) -> tuple[float, float, float]:
    if isinstance(bg, str):
        s = bg.strip().lstrip("#")
        names = {"black": (0.0, 0.0, 0.0), "white": (1.0, 1.0, 1.0)}
        if bg.lower() in names:
            return names[bg.lower()]
        if len(s) == 6:
            try:
                return tuple(int(s[i:i + 2], 16) / 255 for i in (0, 2, 4))  # type: ignore[return-value]
            except ValueError:
                pass
        raise SceneError(f"background {bg!r}: use black, white, #rrggbb or three numbers in [0, 1]")
    try:
        t = tuple(float(x) for x in bg)
    except (TypeError, ValueError) as exc:
        raise SceneError(f"background must be three numbers in [0, 1], got {bg!r}") from exc
    if len(t) != 3 or not all(0.0 <= x <= 1.0 for x in t):
        raise SceneError(f"background must be three numbers in [0, 1], got {bg!r}")
    return t  # type: ignore[return-value]


class Image:
    """A rendered frame (or a rectangle of one).

    Attributes
    ----------
    rgba : ndarray (H, W, 4) float32
        Premultiplied colour and opacity, row 0 at the top.
    scalar : ndarray (H, W) float32 or None
        For ``mip``, ``minip`` and ``average``: the projected data value before the
        transfer function (NaN where the ray missed the volume); None for ``composite``.
    rect : (x0, y0, x1, y1)
        Where this image sits in the full frame of ``size`` = (width, height).
    bbox : (x0, y0, x1, y1) or None
        Bounding rectangle of the non-empty pixels, in full-frame coordinates.
    stats : dict
        ``seconds``, ``samples``, ``rays`` and more, as measured by the renderer.
    """

    def __init__(self, rgba: np.ndarray, scalar: np.ndarray | None = None, *,
                 rect: Sequence[int] | None = None, size: Sequence[int] | None = None,
                 bbox: Sequence[int] | None = None, method: str = "composite",
                 stats: dict | None = None) -> None:
        self.rgba = rgba
        self.scalar = scalar
        h, w = rgba.shape[:2]
        self.rect = tuple(rect) if rect is not None else (0, 0, w, h)
        self.size = tuple(size) if size is not None else (w, h)
        self.bbox = tuple(bbox) if bbox is not None else None
        self.method = method
        self.stats = dict(stats or {})

    @property
    def width(self) -> int:
        return self.rgba.shape[1]

    @property
    def height(self) -> int:
        return self.rgba.shape[0]

    def over(self, background: Any = (0.0, 0.0, 0.0)) -> np.ndarray:
        """RGB float32 over an opaque background."""
        bg = np.asarray(_background(background), np.float32)
        return self.rgba[..., :3] + (1.0 - self.rgba[..., 3:4]) * bg

    def to_uint8(self, background: Any = (0.0, 0.0, 0.0)) -> np.ndarray:
        """8-bit RGB over ``background``; ``background=None`` gives straight-alpha RGBA."""
        from .. import _native
        rgba = np.ascontiguousarray(self.rgba, dtype=np.float32)
        if background is None:
            return _native.to_rgba8(rgba)
        return _native.to_rgb8(rgba, _background(background))

    def png_bytes(self, background: Any = (0.0, 0.0, 0.0), fast: bool = True) -> bytes:
        from .. import _native
        return _native.encode_png(self.to_uint8(background), fast)

    def save(self, path: str | os.PathLike, background: Any = (0.0, 0.0, 0.0)) -> str:
        """Write a PNG (RGB over ``background``; ``background=None`` keeps alpha)."""
        p = os.fspath(path)
        if not p.lower().endswith(".png"):
            raise SceneError(f"{p}: images are written as PNG; give a path ending in .png")
        from .._files import write_atomic
        return write_atomic(p, self.png_bytes(background, fast=False))

    def _repr_png_(self) -> bytes:
        return self.png_bytes()

    def __repr__(self) -> str:
        s = self.stats.get("seconds")
        t = f" {s * 1e3:.1f} ms" if s is not None else ""
        return f"<Image {self.width}x{self.height} {self.method}{t}>"


@dataclass
class Partial:
    """A partial image: what one renderer produced for its rectangle and brick.

    ``kind`` is ``"color"`` (``rgba`` premultiplied) or ``"scalar"`` (``value``
    and ``count``: max, min or sum of samples and how many were taken).
    """

    method: str
    kind: str
    rect: tuple[int, int, int, int]
    size: tuple[int, int]
    bbox: tuple[int, int, int, int] | None
    rgba: np.ndarray | None = None
    value: np.ndarray | None = None
    count: np.ndarray | None = None
    stats: dict | None = None

    @property
    def active_pixels(self) -> int:
        """Pixels that received anything (opacity > 0, or at least one sample)."""
        if self.bbox is None:
            return 0
        if self.kind == "color":
            return int(np.count_nonzero(self.rgba[..., 3] > 0))
        return int(np.count_nonzero(self.count > 0))

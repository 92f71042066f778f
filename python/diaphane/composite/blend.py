"""Blending partial images in visibility order (the serial reference of compositing).

Composite partials blend with premultiplied ``over``; projections combine their
(value, count) images by max, min or sum.  Rectangles may differ: a partial
only covers its screen rectangle, and only the overlap is touched.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np

from .. import _native
from ..model.image import Partial
from ..model.methods import method_info


def empty_partial(method: str, size: tuple[int, int], rect: tuple[int, int, int, int] | None = None) -> Partial:
    """An image of identities (transparent, -inf/+inf/0 with zero counts) covering ``rect``."""
    info = method_info(method)
    w, h = size
    rect = tuple(rect) if rect is not None else (0, 0, w, h)
    rw, rh = rect[2] - rect[0], rect[3] - rect[1]
    if info["partial"] == "color":
        return Partial(info["name"], "color", rect, (w, h), None, rgba=np.zeros((rh, rw, 4), np.float32))
    ident = {"max": -np.inf, "min": np.inf, "sum": 0.0}[info["blend"]]
    return Partial(info["name"], "scalar", rect, (w, h), None,
                   value=np.full((rh, rw), ident, np.float32), count=np.zeros((rh, rw), np.uint32))


def blend_into(dst: Partial, src: Partial, src_in_front: bool) -> None:
    """Blend ``src`` into ``dst`` in place on the overlap of their rectangles."""
    if src.kind != dst.kind or src.size != dst.size:
        raise ValueError("partial images of different kinds or image sizes")
    if src.kind == "color":
        _native.blend_color(dst.rgba, dst.rect, np.ascontiguousarray(src.rgba), src.rect, src_in_front)
    else:
        _native.blend_scalar(dst.value, dst.count, dst.rect, np.ascontiguousarray(src.value),
                             np.ascontiguousarray(src.count), src.rect, method_info(src.method)["blend"])
    _grow_bbox(dst, src)


def copy_into(dst: Partial, src: Partial) -> None:
    """Put ``src`` into ``dst`` on the overlap of their rectangles, where ``dst``
    still holds identities (a new region of :func:`empty_partial`): what
    blending it there would give.  Colour is copied, one pass instead of the
    blend's read, modify and write of both images, and for finite pixels the
    same bits (``f + (1 − a)·0 = f``); scalar partials are blended (a pixel
    with no sample keeps the identity, whatever value it carries)."""
    if src.kind != dst.kind or src.size != dst.size:
        raise ValueError("partial images of different kinds or image sizes")
    if src.kind != "color":
        blend_into(dst, src, src_in_front=True)
        return
    d, r = dst.rect, src.rect
    x0, y0, x1, y1 = max(d[0], r[0]), max(d[1], r[1]), min(d[2], r[2]), min(d[3], r[3])
    if x1 > x0 and y1 > y0:
        np.copyto(dst.rgba[y0 - d[1]:y1 - d[1], x0 - d[0]:x1 - d[0]],
                  src.rgba[y0 - r[1]:y1 - r[1], x0 - r[0]:x1 - r[0]])
    _grow_bbox(dst, src)


def _grow_bbox(dst: Partial, src: Partial) -> None:
    """``dst``'s bounding box of content, grown by ``src``'s."""
    if src.bbox is not None:
        b = src.bbox
        dst.bbox = b if dst.bbox is None else (min(dst.bbox[0], b[0]), min(dst.bbox[1], b[1]),
                                               max(dst.bbox[2], b[2]), max(dst.bbox[3], b[3]))


def composite_in_order(partials: Iterable[Partial], method: str, size: tuple[int, int]) -> Partial:
    """Blend partials given front to back into one full-frame partial."""
    out = empty_partial(method, size)
    for p in partials:
        blend_into(out, p, src_in_front=False)
    return out

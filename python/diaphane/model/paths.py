"""Camera paths: sequences of cameras for animations and benchmarks.

``orbit``: a full turn about the view-up axis.  ``zoom-in`` (after the classic
zoom experiments of view-dependent load balancing): 12 frames from the given
view toward the octant at the (x_max, y_max, z_max) corner of the volume, until
that eighth of the volume fills the view (focal point at the octant's centre,
as close as the octant's eight corners still fit in the image), then 8 frames
still; ``zoom-out`` is the reverse.  A path may
also come from a JSON file: a list of cameras (``Camera.to_dict``), or an
object with a ``cameras`` list.
"""

from __future__ import annotations

import json
import math
import os
from typing import Any

import numpy as np

from ..errors import SceneError
from .camera import Camera

PATHS = ("orbit", "zoom-in", "zoom-out")

ZOOM_MOVING, ZOOM_STILL = 12, 8
ORBIT_FRAMES = 36


def _zoom(domain: Any, start: Camera, aspect: float = 1.0) -> list[Camera]:
    lo, hi = (np.asarray(b, float) for b in domain.bounds)
    centre = (lo + hi) / 2
    target = centre + (hi - centre) / 2           # the centre of the high octant
    f0 = np.asarray(start.focal_point, float)
    back = np.asarray(start.position, float) - f0
    corners = [np.where([n >> a & 1 for a in range(3)], hi, centre) for n in range(8)]

    def camera(t: float, scale: float) -> Camera:
        focal = f0 + t * (target - f0)
        kw = {"fov": start.fov} if not start.orthographic else {"view_height": start.view_height * scale}
        return Camera(tuple(focal + back * scale), tuple(focal), start.view_up, projection=start.projection, **kw)

    def fits(scale: float) -> bool:
        cam = camera(1.0, scale)
        f, r, u = cam.basis()
        if cam.orthographic:
            half_h = cam.view_height / 2
            return all(abs(np.dot(c - cam.focal_point, u)) <= half_h and
                       abs(np.dot(c - cam.focal_point, r)) <= half_h * aspect for c in corners)
        tan_h = math.tan(math.radians(cam.fov) / 2)
        for c in corners:
            v = c - np.asarray(cam.position)
            depth = float(np.dot(v, f))
            if depth <= 0 or abs(np.dot(v, u)) > tan_h * depth or abs(np.dot(v, r)) > tan_h * aspect * depth:
                return False
        return True

    a, b = 0.0, 1.0  # the smallest scale at which the octant still fits
    if fits(b):
        for _ in range(40):
            m = 0.5 * (a + b)
            a, b = (a, m) if fits(m) else (m, b)
    end = b
    cams = []
    for i in range(ZOOM_MOVING + ZOOM_STILL):
        t = min(i, ZOOM_MOVING - 1) / (ZOOM_MOVING - 1)
        cams.append(camera(t, 1.0 + t * (end - 1.0)))
    return cams


def camera_path(name: str, domain: Any, start: Camera, frames: int | None = None, aspect: float = 1.0) -> list[Camera]:
    """The cameras of path ``name`` (or of a JSON file) starting from ``start``;
    with ``frames``, resampled to that many (a file's cameras are used as they are
    and must number ``frames`` when it is given)."""
    if name == "orbit":
        n = frames or ORBIT_FRAMES
        return [start.orbit(360.0 * i / n, 0.0) for i in range(n)]
    if name in ("zoom-in", "zoom-out"):
        cams = _zoom(domain, start, aspect)
        if name == "zoom-out":
            cams = cams[::-1]
        if frames and frames != len(cams):
            cams = [cams[round(i * (len(cams) - 1) / max(frames - 1, 1))] for i in range(frames)]
        return cams
    if name.lower().endswith(".json") or os.path.exists(name):
        return _from_file(name, frames)
    raise SceneError(f"unknown camera path {name!r}; choose one of {', '.join(PATHS)} or give a JSON file")


def _from_file(path: str, frames: int | None) -> list[Camera]:
    try:
        with open(path) as fh:
            d = json.load(fh)
    except FileNotFoundError:
        raise SceneError(f"{path}: camera path file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SceneError(f"{path}: not a camera path (a JSON list of cameras): {exc}") from None
    items = d.get("cameras") if isinstance(d, dict) else d
    if not isinstance(items, list) or not items:
        raise SceneError(f"{path}: a camera path is a non-empty JSON list of cameras")
    cams = []
    for i, c in enumerate(items):
        try:
            cams.append(Camera.from_dict(c))
        except SceneError as exc:
            raise SceneError(f"{path}: camera {i}: {exc}") from None
    if frames and len(cams) != frames:
        raise SceneError(f"{path}: has {len(cams)} cameras for {frames} frames")
    return cams

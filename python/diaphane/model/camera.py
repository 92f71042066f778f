"""Cameras (DESIGN §2): right-handed world, perspective or orthographic.

``position``, ``focal_point`` and ``view_up``, and either a vertical field of view
``fov`` in degrees or ``projection="orthographic"`` with ``view_height``, the full
height of the view in world units (VTK's parallel scale is half of it).  Image
row 0 is the top row; the ray of pixel ``(px, py)`` passes through the pixel
centre ``(px + 0.5, py + 0.5)``.

Angles of :meth:`Camera.fit` and :meth:`Camera.orbit`: at azimuth 0 and
elevation 0 the camera looks along +y with +z up; azimuth turns it
counter-clockwise about the up axis seen from above, elevation raises it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ..errors import SceneError

PROJECTIONS = ("perspective", "orthographic")

#: The angles of the default view of a volume (:meth:`Camera.fit` with no angles).
DEFAULT_AZIMUTH = 30.0
DEFAULT_ELEVATION = 20.0


def _vec(v: Any, name: str, what: str = "camera ") -> tuple[float, float, float]:
    try:
        t = tuple(float(x) for x in v)
    except (TypeError, ValueError) as exc:
        raise SceneError(f"{what}{name} must be three numbers, got {v!r}") from exc
    if len(t) != 3 or not all(math.isfinite(x) for x in t):
        raise SceneError(f"{what}{name} must be three finite numbers, got {v!r}")
    return t  # type: ignore[return-value]


@dataclass(frozen=True)
class Camera:
    """A pinhole (perspective) or parallel (orthographic) camera.

    Examples
    --------
    >>> cam = Camera((0, -5, 0), (0, 0, 0), (0, 0, 1), fov=30.0)
    >>> ortho = Camera((0, -5, 0), (0, 0, 0), (0, 0, 1), projection="orthographic", view_height=2.0)
    >>> cam.orbit(90, 0).position  # doctest: +ELLIPSIS
    (5.0, ...)
    """

    position: tuple[float, float, float]
    focal_point: tuple[float, float, float] = (0.0, 0.0, 0.0)
    view_up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov: float = 30.0
    projection: str = "perspective"
    view_height: float | None = field(default=None)

    def __post_init__(self) -> None:
        pos = _vec(self.position, "position")
        foc = _vec(self.focal_point, "focal_point")
        up = _vec(self.view_up, "view_up")
        object.__setattr__(self, "position", pos)
        object.__setattr__(self, "focal_point", foc)
        object.__setattr__(self, "view_up", up)
        if self.projection not in PROJECTIONS:
            raise SceneError(f"camera projection must be one of {PROJECTIONS}, got {self.projection!r}")
        d = np.subtract(foc, pos)
        if not np.any(d):
            raise SceneError(f"camera position and focal_point coincide at {pos}")
        un = np.linalg.norm(up)
        if un == 0 or np.linalg.norm(np.cross(d / np.linalg.norm(d), np.divide(up, un))) < 1e-9:
            raise SceneError(f"camera view_up {up} is zero or parallel to the view direction")
        try:
            fov = float(self.fov)
        except (TypeError, ValueError) as exc:
            raise SceneError(f"camera fov must be a number, got {self.fov!r}") from exc
        object.__setattr__(self, "fov", fov)
        if self.projection == "perspective":
            _perspective_fov(fov)
        else:
            if self.view_height is None:
                raise SceneError("an orthographic camera needs view_height (full view height in world units)")
            vh = float(self.view_height)
            if not (math.isfinite(vh) and vh > 0):
                raise SceneError(f"camera view_height must be positive, got {self.view_height!r}")
            object.__setattr__(self, "view_height", vh)

    # -- derived quantities ----------------------------------------------------
    @property
    def direction(self) -> np.ndarray:
        d = np.subtract(self.focal_point, self.position)
        return d / np.linalg.norm(d)

    @property
    def distance(self) -> float:
        return float(np.linalg.norm(np.subtract(self.focal_point, self.position)))

    @property
    def orthographic(self) -> bool:
        return self.projection == "orthographic"

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(forward, right, up) unit vectors, as the renderer computes them."""
        f = self.direction
        r = np.cross(f, self.view_up)
        r = r / np.linalg.norm(r)
        return f, r, np.cross(r, f)

    # -- construction helpers --------------------------------------------------
    @classmethod
    def fit(cls, volume: Any, azimuth: float = DEFAULT_AZIMUTH, elevation: float = DEFAULT_ELEVATION,
            fov: float = 30.0, projection: str = "perspective", aspect: float = 1.0,
            margin: float = 1.05) -> "Camera":
        """A camera that sees the whole of ``volume`` (its bounding sphere) from the given angles.

        ``aspect`` is the image width / height; ``margin`` > 1 leaves a border.
        """
        lo, hi = volume.bounds
        centre = np.add(lo, hi) / 2
        radius = 0.5 * float(np.linalg.norm(np.subtract(hi, lo))) * float(margin)
        azimuth, elevation = _angle("azimuth", azimuth), _angle("elevation", elevation)
        if projection != "orthographic":
            _perspective_fov(fov)  # before the distance is derived from it
        az, el = math.radians(float(azimuth)), math.radians(float(elevation))
        if abs(math.cos(el)) < 1e-9:
            raise SceneError(f"elevation {elevation} looks straight along the up axis; use |elevation| < 90")
        back = np.array([math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el)])
        if projection == "orthographic":
            vh = 2 * radius / min(1.0, float(aspect))
            return cls(tuple(centre + back * radius * 4), tuple(centre), (0.0, 0.0, 1.0),
                       fov=fov, projection="orthographic", view_height=vh)
        half = math.radians(float(fov)) / 2
        half_h = math.atan(math.tan(half) * min(1.0, float(aspect)))
        dist = radius / math.sin(min(half, half_h))
        return cls(tuple(centre + back * dist), tuple(centre), (0.0, 0.0, 1.0), fov=fov)

    def orbit(self, azimuth: float = 0.0, elevation: float = 0.0) -> "Camera":
        """Turn the camera about the focal point: ``azimuth`` about ``view_up``,
        ``elevation`` about the camera's right axis (degrees)."""
        azimuth, elevation = _angle("azimuth", azimuth), _angle("elevation", elevation)
        f, r, u = self.basis()
        foc = np.asarray(self.focal_point)
        back = np.subtract(self.position, foc)
        back = _rotate(back, np.asarray(self.view_up) / np.linalg.norm(self.view_up), math.radians(azimuth))
        r2 = _rotate(r, np.asarray(self.view_up) / np.linalg.norm(self.view_up), math.radians(azimuth))
        back = _rotate(back, r2, -math.radians(elevation))
        up = _rotate(u, r2, -math.radians(elevation)) if elevation else np.asarray(self.view_up)
        return replace(self, position=tuple(foc + back), view_up=tuple(up))

    def zoom(self, factor: float) -> "Camera":
        """Magnify by ``factor`` (> 1 comes closer / narrows the orthographic view)."""
        if not factor > 0:
            raise SceneError(f"zoom factor must be positive, got {factor!r}")
        if self.orthographic:
            return replace(self, view_height=self.view_height / factor)
        foc = np.asarray(self.focal_point)
        return replace(self, position=tuple(foc + (np.subtract(self.position, foc)) / factor))

    def pan(self, dx: float, dy: float) -> "Camera":
        """Shift the view by ``dx``, ``dy`` in units of the view height at the focal point."""
        _, r, u = self.basis()
        h = self.view_height if self.orthographic else 2 * self.distance * math.tan(math.radians(self.fov) / 2)
        shift = (r * dx + u * dy) * h
        return replace(self, position=tuple(np.add(self.position, shift)),
                       focal_point=tuple(np.add(self.focal_point, shift)))

    # -- (de)serialisation -----------------------------------------------------
    def native(self) -> tuple:
        extent = self.view_height if self.orthographic else self.fov
        return (self.position, self.focal_point, self.view_up, self.projection, float(extent))

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"position": list(self.position), "focal_point": list(self.focal_point),
                             "view_up": list(self.view_up), "projection": self.projection}
        if self.orthographic:
            d["view_height"] = self.view_height
        else:
            d["fov"] = self.fov
        return d

    @classmethod
    def from_dict(cls, d: Any) -> "Camera":
        if not isinstance(d, dict):
            raise SceneError(f"camera must be an object, got {type(d).__name__}")
        allowed = {"position", "focal_point", "view_up", "fov", "projection", "view_height"}
        unknown = set(d) - allowed
        if unknown:
            raise SceneError(f"camera: unknown field(s) {', '.join(sorted(unknown))}")
        if "position" not in d:
            raise SceneError("camera: missing field 'position'")
        return cls(**d)


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' rotation of ``v`` about unit ``axis`` by ``angle`` radians."""
    v = np.asarray(v, dtype=float)
    c, s = math.cos(angle), math.sin(angle)
    return v * c + np.cross(axis, v) * s + axis * np.dot(axis, v) * (1 - c)


def _perspective_fov(value: Any) -> float:
    """A perspective camera's vertical field of view: degrees in (0, 180)."""
    f = _angle("camera fov", value)
    if not 0.0 < f < 180.0:
        raise SceneError(f"camera fov must be in (0, 180) degrees, got {value!r}")
    return f


def _angle(name: str, value: Any) -> float:
    """An angle argument in degrees: a finite number."""
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise SceneError(f"{name} must be a number of degrees, got {value!r}") from exc
    if not math.isfinite(v):
        raise SceneError(f"{name} must be a finite number of degrees, got {value!r}")
    return v

"""``render()``: one frame of a volume, or a rectangle of one, or one brick of one."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, asdict
from typing import Any, Callable, Sequence

import numpy as np

from .camera import Camera
from .errors import DataWarning, SceneError
from .image import Image
from .transfer import TransferFunction
from .volume import Brick, Volume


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


def method_names() -> list[str]:
    """Names of the render methods, from the registry in the Rust core."""
    from . import _native
    return [m["name"] for m in _native.methods()]


def method_info(name: str) -> dict:
    """Registry entry of a method (by name or alias)."""
    from . import _native
    key = str(name).strip().lower()
    for m in _native.methods():
        if key == m["name"] or key in m["aliases"]:
            return m
    raise SceneError(f"unknown render method {name!r}; choose one of {', '.join(method_names())}")


def shading_arg(shading: Any) -> tuple | None:
    if shading is None or shading is False:
        return None
    if shading is True:
        s = Shading()
    elif isinstance(shading, Shading):
        s = shading
    elif isinstance(shading, dict):
        s = Shading(**shading)
    else:
        raise SceneError(f"shading must be True, False or a Shading, got {shading!r}")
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


def crop_arg(volume: Any, crop: Any, space: str) -> tuple | None:
    """A closed world-space crop box from ``((x0, y0, z0), (x1, y1, z1))`` in world or voxel units."""
    if crop is None:
        return None
    try:
        lo, hi = (tuple(float(v) for v in crop[0]), tuple(float(v) for v in crop[1]))
    except (TypeError, ValueError, IndexError) as exc:
        raise SceneError(f"crop must be ((x0, y0, z0), (x1, y1, z1)), got {crop!r}") from exc
    if len(lo) != 3 or len(hi) != 3:
        raise SceneError(f"crop must be ((x0, y0, z0), (x1, y1, z1)), got {crop!r}")
    if space == "voxel":
        lo = tuple(o + v * s for o, v, s in zip(volume.origin, lo, volume.spacing))
        hi = tuple(o + v * s for o, v, s in zip(volume.origin, hi, volume.spacing))
    elif space != "world":
        raise SceneError(f"crop_space must be 'world' or 'voxel', got {space!r}")
    if any(not (math.isfinite(a) and math.isfinite(b)) or b < a for a, b in zip(lo, hi)):
        raise SceneError(f"crop box must be finite with low <= high on each axis, got {crop!r}")
    return lo, hi


#: Task shapes of the renderer: "auto" (the default: long thin tiles along the
#: screen direction that is nearest in memory), square tiles; scanlines and
#: single pixels exist to measure what the task size costs
#: (``task_shape(name, width)``).
TASK_SHAPES = ("auto", "tile", "scanline", "pixel")


def task_shape(name: str, width: int, tile: Sequence[int] = (16, 16)) -> tuple[int, int] | None:
    if name == "auto":
        return None
    if name == "tile":
        return (int(tile[0]), int(tile[1]))
    if name == "scanline":
        return (int(width), 1)
    if name == "pixel":
        return (1, 1)
    raise SceneError(f"unknown task shape {name!r}; choose one of {', '.join(TASK_SHAPES)}")


def execution_profile(workers: Sequence[tuple], wall: float) -> dict:
    """Per render worker: seconds rendering, in task overhead (between its first
    and last task, not rendering) and waiting (before its first and after its
    last task); the load imbalance is the spread of the workers' finishing
    times over the frame's duration."""
    rows = []
    for tasks, busy, first, last in workers:
        span = (last - first) if tasks else 0.0
        rows.append({"tasks": int(tasks), "render": busy, "overhead": max(span - busy, 0.0),
                     "waiting": max(wall - span, 0.0)})
    ends = [w[3] for w in workers if w[0]]
    imbalance = (max(ends) - min(ends)) / wall if ends and wall > 0 else 0.0
    return {"wall": wall, "workers": rows, "imbalance": imbalance}


def _size(width: Any, height: Any) -> tuple[int, int]:
    try:
        w, h = int(width), int(height)
    except (TypeError, ValueError) as exc:
        raise SceneError(f"image size must be integers, got {width!r}x{height!r}") from exc
    if w != width or h != height or w <= 0 or h <= 0 or w * h > 1 << 28:
        raise SceneError(f"image size must be positive integers (at most 2**28 pixels), got {width!r}x{height!r}")
    return w, h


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


def frame_args(camera: Any, tf: Any, width: Any, height: Any, method: str,
               rect: Sequence[int] | None) -> tuple[int, int, dict, tuple | None]:
    """Check what every partial render takes: ``(w, h, method info, rect)``."""
    if not isinstance(camera, Camera):
        raise SceneError(f"camera must be a diaphane.Camera, got {type(camera).__name__}")
    if not isinstance(tf, TransferFunction):
        raise SceneError(f"tf must be a diaphane.TransferFunction, got {type(tf).__name__}")
    w, h = _size(width, height)
    info = method_info(method)
    if rect is not None:
        rect = tuple(int(v) for v in rect)
        if len(rect) != 4:
            raise SceneError(f"rect must be (x0, y0, x1, y1), got {rect!r}")
    return w, h, info, rect


def render_partial(volume: Volume | Brick, camera: Camera, tf: TransferFunction, width: int, height: int,
                   *, step: float = 0.5, method: str = "composite", shading: Any = False,
                   early_termination: Any = 0.99, crop: Any = None, crop_space: str = "world",
                   rect: Sequence[int] | None = None, threads: int | None = None,
                   tile: Sequence[int] | None = None, skipping: bool = True,
                   progress: Callable[[int, int], Any] | None = None, renderer: str = "cpu",
                   gpu_budget: int | None = None, gpu_format: str | None = None) -> Partial:
    """Render ``volume`` (a whole :class:`Volume` or one :class:`Brick`) into ``rect``.

    No transfer function default here: for bricks it must come from the whole
    volume (DESIGN §2), so the caller passes it.
    """
    w, h, info, rect = frame_args(camera, tf, width, height, method, rect)
    try:
        step_f = float(step)
    except (TypeError, ValueError) as exc:
        raise SceneError(f"step must be a number of voxel spacings, got {step!r}") from exc
    if not (math.isfinite(step_f) and step_f > 0):
        raise SceneError(f"step must be positive (in units of the smallest voxel spacing), got {step!r}")
    handle = volume.native()
    owned = volume.owned if isinstance(volume, Brick) else None
    backend = resolve_renderer(renderer)
    out = _native_render(handle, camera, w, h, tf, rect=rect, owned=owned, step=step_f,
                         method=info["name"], shading=shading_arg(shading) if info["uses_opacity"] else None,
                         early_termination=early_termination_arg(early_termination),
                         crop=crop_arg(volume, crop, crop_space), tile=None if tile is None else tuple(int(t) for t in tile),
                         threads=threads, skipping=bool(skipping), progress=progress, renderer=backend,
                         gpu_budget=None if gpu_budget is None else int(gpu_budget), gpu_format=gpu_format)
    stats = {k: out[k] for k in ("samples", "rays", "tiles", "seconds", "built_macrocells", "classified")}
    stats["renderer"] = backend
    if "gpu" in out:
        stats["gpu"] = out["gpu"]
    stats["profile"] = execution_profile(out["workers"], out["loop_seconds"])
    return Partial(method=info["name"], kind=out["kind"], rect=tuple(out["rect"]), size=(w, h),
                   bbox=out["bbox"], rgba=out.get("rgba"), value=out.get("value"), count=out.get("count"),
                   stats=stats)


RENDERERS = ("cpu", "gpu", "auto")


def gpu_info() -> dict | None:
    """The GPU adapter's description, or None when there is none (the reason is in
    :func:`gpu_unavailable_reason`)."""
    from . import _native
    from .errors import GpuUnavailable
    try:
        return _native.gpu_info()
    except GpuUnavailable:
        return None


def gpu_unavailable_reason() -> str | None:
    from . import _native
    from .errors import GpuUnavailable
    try:
        _native.gpu_info()
        return None
    except GpuUnavailable as exc:
        return str(exc)


def resolve_renderer(name: str) -> str:
    """``cpu``, ``gpu`` or ``auto`` (the GPU when an adapter exists, else the CPU)."""
    key = str(name).strip().lower()
    if key not in RENDERERS:
        raise SceneError(f"renderer must be one of {', '.join(RENDERERS)}, got {name!r}")
    if key == "auto":
        return "gpu" if gpu_info() is not None else "cpu"
    if key == "gpu":
        reason = gpu_unavailable_reason()
        if reason is not None:
            from .errors import GpuUnavailable
            raise GpuUnavailable(f"--renderer gpu: {reason}")
    return key


def _native_render(handle, camera, w, h, tf, **kw):
    from . import _native
    return _native.render(handle, camera.native(), w, h, tf.native(), **kw)


def finish(partial: Partial, tf: TransferFunction) -> Image:
    """Turn a (composited) partial image into an :class:`Image`: projections get
    their colour map here, once, after the last composite."""
    if partial.kind == "color":
        return Image(partial.rgba, None, rect=partial.rect, size=partial.size, bbox=partial.bbox,
                     method=partial.method, stats=partial.stats)
    from . import _native
    rgba, scalar = _native.finish_projection(partial.method, np.ascontiguousarray(partial.value),
                                             np.ascontiguousarray(partial.count), tf.native())
    return Image(rgba, scalar, rect=partial.rect, size=partial.size, bbox=partial.bbox,
                 method=partial.method, stats=partial.stats)


def default_transfer_function(volume: Volume) -> TransferFunction:
    """The default: grayscale semi-transparent ramp over the volume's finite range."""
    lo, hi = volume.value_range
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise SceneError(f"{volume!r} has no finite value; give a transfer function explicitly")
    if hi <= lo:
        hi = lo + 1.0
    return TransferFunction.default((lo, hi))


def render(volume: Volume, camera: Camera | None = None, tf: TransferFunction | None = None,
           width: int = 512, height: int = 512, step: float = 0.5, method: str = "composite",
           shading: Any = False, early_termination: Any = 0.99, *, crop: Any = None,
           crop_space: str = "world", rect: Sequence[int] | None = None, threads: int | None = None,
           tile: Sequence[int] | None = None, skipping: bool = True,
           progress: Callable[[int, int], Any] | None = None, renderer: str = "cpu",
           gpu_budget: int | None = None, gpu_format: str | None = None, unit_distance: Any = None) -> Image:
    """Render a volume (or a :class:`~diaphane.Mesh`, by cell projection).

    Parameters
    ----------
    volume : Volume
    camera : Camera, optional
        Defaults to ``Camera.fit(volume, aspect=width / height)``.
    tf : TransferFunction, optional
        Defaults to :meth:`TransferFunction.default` over the finite value range.
    width, height : int
        Image size in pixels.
    step : float
        Lattice step in units of the smallest voxel spacing.
    method : str
        ``composite``, ``mip``, ``minip`` or ``average`` (see :func:`method_names`).
    shading : bool or Shading
        Blinn–Phong with a headlight (composite only).
    early_termination : float or None
        Stop rays at this opacity; ``None`` renders exactly.
    crop : ((x0, y0, z0), (x1, y1, z1)), optional
        Closed axis-aligned box limiting what is rendered, in ``crop_space``
        (``"world"`` or ``"voxel"`` coordinates).
    rect : (x0, y0, x1, y1), optional
        Render only this rectangle of the image (the result covers just it).
    threads : int, optional
        Render threads (default: all cores).
    tile : (w, h), optional
        Task shape; by default one chosen per view (long thin tiles along the
        screen direction nearest in memory). ``(width, 1)`` scanlines and
        ``(1, 1)`` pixels exist for measuring.
    skipping : bool
        Empty-space skipping (on by default; it never changes the image, and
        turning it off exists to measure its gain).
    progress : callable(done, total), optional
        Called now and then with the number of tiles done.
    renderer : ``"cpu"``, ``"gpu"``, ``"auto"`` or ``"projection"``
        The backend (``auto``: a GPU adapter when one exists).  The GPU renders
        the same image within the tolerance stated in ``docs/gpu.md``;
        ``projection`` renders the voxel cells by cell projection
        (``docs/meshes.md``).
    unit_distance : float, optional
        Meshes: the world length the opacity is given for (default: the
        median edge length).
    gpu_budget : int, optional
        Bytes of GPU memory the volume may use; a larger volume is rendered in
        bricks that are uploaded, rendered and evicted as needed.
    gpu_format : str, optional
        Force the texture format (``r8unorm``, ``r16unorm``, ``r16snorm``, ``r32float``).

    Returns
    -------
    Image

    Examples
    --------
    >>> import diaphane
    >>> vol = diaphane.datasets.marschner_lobb(32)
    >>> img = diaphane.render(vol, width=64, height=48)
    >>> img.rgba.shape
    (48, 64, 4)
    """
    from .mesh import Mesh, render_mesh, render_volume_projection
    if isinstance(volume, Mesh) or (renderer == "projection" and isinstance(volume, Volume)):
        kw = dict(method=method, early_termination=early_termination, rect=rect, threads=threads, progress=progress,
                  shading=shading, crop=crop)
        if isinstance(volume, Mesh):
            if renderer not in ("cpu", "auto", "projection"):
                raise SceneError(f"meshes render by cell projection on the CPU; renderer {renderer!r} is for volumes")
            return render_mesh(volume, camera, tf, width, height, unit_distance=unit_distance, **kw)
        return render_volume_projection(volume, camera, tf, width, height, **kw)
    if not isinstance(volume, Volume):
        raise SceneError(f"volume must be a diaphane.Volume or Mesh, got {type(volume).__name__}")
    w, h = _size(width, height)
    if camera is None:
        camera = Camera.fit(volume, aspect=w / h)
    if tf is None:
        tf = default_transfer_function(volume)
    if volume.dtype.kind == "f" and not getattr(volume, "_nan_warned", False) and volume.nan_count:
        volume._nan_warned = True
        warnings.warn(f"{volume!r} has {volume.nan_count} NaN voxels; samples touching them are "
                      "transparent", DataWarning, stacklevel=2)
    part = render_partial(volume, camera, tf, w, h, step=step, method=method, shading=shading,
                          early_termination=early_termination, crop=crop, crop_space=crop_space,
                          rect=rect, threads=threads, tile=tile, skipping=skipping, progress=progress,
                          renderer=renderer, gpu_budget=gpu_budget, gpu_format=gpu_format)
    return finish(part, tf)

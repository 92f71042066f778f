"""``render()``: one frame of a volume, or a rectangle of one, or one brick of one.

Everything goes through :func:`render_scene_partial`: a :class:`~diaphane.Scene`
(validated when it was made), a target (a whole :class:`~diaphane.Volume` or
one :class:`~diaphane.Brick`), a rectangle and the backend options.  The
keyword forms (:func:`render`, :func:`render_partial`) build the scene.
"""

from __future__ import annotations

import warnings
from typing import Any, Callable, Sequence

import numpy as np

from ..errors import DataWarning, SceneError
from ..model.camera import Camera
from ..model.channels import ChannelTransfer, Labels, MultiChannel, channel_args
from ..model.clip import clip_arg
from ..model.image import Image, Partial
from ..model.orientation import is_identity
from ..model.scene import Scene, check_samples_per_ray, crop_arg, shading_arg
from ..model.transfer import TransferFunction
from ..model.volume import Brick, Volume
from .backends import BACKENDS, resolve_renderer
from .gpu_device import resolve_gpu_device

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


def render_scene_partial(target: Any, scene: Scene, *, rect: Sequence[int] | None = None,
                         threads: int | None = None, progress: Callable[[int, int], Any] | None = None,
                         renderer: str | None = None, **options: Any) -> Partial:
    """Render ``target`` (a whole volume, one brick, or a mesh) with ``scene`` into ``rect``.

    The scene's camera and transfer function must be set: for bricks the
    defaults come from the whole volume (DESIGN §2), so the caller resolves them.
    ``renderer`` overrides the scene's backend (a rank of a mixed cluster);
    ``options`` are the backend's own (``tile``, ``skipping``, ``gpu_budget``,
    ``gpu_format``).
    """
    if scene.camera is None or scene.transfer_function is None:
        raise SceneError("render_partial needs a camera and a transfer function (the defaults come from the "
                         "whole volume)")
    if rect is not None:
        rect = tuple(int(v) for v in rect)
        if len(rect) != 4:
            raise SceneError(f"rect must be (x0, y0, x1, y1), got {rect!r}")
    if threads is not None:
        if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
            raise SceneError(f"threads must be a whole number >= 1 (or None for all cores), got {threads!r}")
        threads = int(threads)
    backend = BACKENDS[resolve_renderer(renderer if renderer is not None else scene.renderer, target)]
    for option, able in (("jitter", ("cpu", "gpu")), ("preintegrated", ("cpu", "gpu"))):
        if getattr(scene, option) and backend.name == "projection":
            raise SceneError(f"{option}=True does not apply to cell projection: it integrates each cell's segment "
                             f"exactly, with no sampling lattice")
        if getattr(scene, option) and backend.name not in able:
            raise SceneError(f"{option}=True is not supported by the {backend.name} renderer yet; use "
                             f"renderer={' or '.join(repr(b) for b in able)}")
    return backend.render(target, scene, rect=rect, threads=threads, progress=progress, **options)


def ray_cast(target: Volume | Brick, scene: Scene, backend: str, *, rect=None, threads: int | None = None,
             progress: Callable[[int, int], Any] | None = None, tile: Sequence[int] | None = None,
             skipping: bool = True, gpu_budget: int | None = None, gpu_format: str | None = None,
             gpu_device: Any = None, brick_budget: int | None = None) -> Partial:
    """A ray-casting row of the backend table: the binding renders ``target``'s
    owned region with the ``backend`` it names."""
    if not isinstance(target, (Volume, Brick)):
        raise SceneError(f"the ray casters render a diaphane.Volume or Brick, got {type(target).__name__}")
    info = scene.method_info
    from .. import _native
    chans = channel_args(target, scene.transfer_function)
    tf = scene.transfer_function
    if chans is not None:  # the primary's table is not sampled: any one does
        tf = next((t for t in getattr(tf, "tfs", []) if t is not None), None) or TransferFunction.default((0, 1))
    elif isinstance(tf, ChannelTransfer):
        raise SceneError(f"one transfer function per channel ({len(tf.tfs)} given) needs a diaphane.MultiChannel, "
                         f"got {target!r}")
    out = _native.render(target.native(), scene.camera.native(), scene.width, scene.height,
                         tf.native(), rect=rect, channels=chans,
                         owned=target.owned if isinstance(target, Brick) else None, step=scene.step,
                         method=info["name"], shading=shading_arg(scene.shading) if info["uses_opacity"] else None,
                         early_termination=scene.early_termination,
                         crop=crop_arg(target, scene.crop, scene.crop_space),
                         clip_planes=clip_arg(target, scene.clip_planes),
                         tile=None if tile is None else tuple(int(t) for t in tile), threads=threads,
                         skipping=bool(skipping), progress=progress, renderer=backend,
                         gpu_budget=None if gpu_budget is None else int(gpu_budget), gpu_format=gpu_format,
                         direction=None if is_identity(target.direction) else target.direction,
                         opacity_unit=getattr(target, "opacity_unit", None),
                         gpu_device=resolve_gpu_device(gpu_device),
                         brick_budget=None if brick_budget is None else int(brick_budget), jitter=scene.jitter,
                         preintegrated=scene.preintegrated)
    stats = {k: out[k] for k in ("samples", "rays", "tiles", "seconds", "built_macrocells", "classified")}
    stats.update({k: out[k] for k in ("bricked", "built_bricks", "visible_cells", "built_visible_cells") if k in out})
    stats["renderer"] = backend
    if "gpu" in out:
        stats["gpu"] = out["gpu"]
    stats["profile"] = execution_profile(out["workers"], out["loop_seconds"])
    return Partial(method=info["name"], kind=out["kind"], rect=tuple(out["rect"]), size=scene.size,
                   bbox=out["bbox"], rgba=out.get("rgba"), value=out.get("value"), count=out.get("count"),
                   stats=stats)


def finish(partial: Partial, tf: TransferFunction) -> Image:
    """Turn a (composited) partial image into an :class:`Image`: projections get
    their colour map here, once, after the last composite."""
    if partial.kind == "color":
        return Image(partial.rgba, None, rect=partial.rect, size=partial.size, bbox=partial.bbox,
                     method=partial.method, stats=partial.stats)
    from .. import _native
    rgba, scalar = _native.finish_projection(partial.method, np.ascontiguousarray(partial.value),
                                             np.ascontiguousarray(partial.count), tf.native())
    return Image(rgba, scalar, rect=partial.rect, size=partial.size, bbox=partial.bbox,
                 method=partial.method, stats=partial.stats)


def render_scene(volume: Any, scene: Scene, **options: Any) -> Image:
    """Render a whole volume (or a mesh) with ``scene`` (its defaults filled in
    from the data) at the scene's level of the volume's pyramid; ``options`` are
    the backend options of :func:`render_scene_partial`."""
    from ..mesh import Mesh
    if not isinstance(volume, (Volume, Mesh)):
        raise SceneError(f"volume must be a diaphane.Volume or Mesh, got {type(volume).__name__}")
    if scene.level:
        if not isinstance(volume, Volume) or isinstance(volume, (MultiChannel, Labels)):
            raise SceneError(f"level={scene.level}: pyramid levels are for scalar volumes, "
                             f"not a {type(volume).__name__}")
        from ..io.pyramid import level_volume
        volume = level_volume(volume, scene.level, scene.time_step)
    if isinstance(volume, MultiChannel):
        tf = scene.transfer_function
        tf = ChannelTransfer.default_for(volume) if tf is None else \
            tf.filled(volume) if isinstance(tf, ChannelTransfer) else tf
        scene = scene.replace(transfer_function=tf)
    elif isinstance(volume, Labels) and scene.transfer_function is None:  # labels take their colours
        scene = scene.replace(transfer_function=TransferFunction.default((0, 1)))
    scene = scene.resolved(_DefaultsOf(volume))
    if isinstance(volume, Volume):
        check_samples_per_ray(repr(volume), volume.dims, volume.spacing, scene.step)
    if isinstance(volume, Volume) and volume.dtype.kind == "f" and not getattr(volume, "_nan_warned", False) \
            and volume.nan_count:
        volume._nan_warned = True
        warnings.warn(f"{volume!r} has {volume.nan_count} NaN voxels; samples touching them are "
                      "transparent", DataWarning, stacklevel=3)
    return finish(render_scene_partial(volume, scene, **options), scene.transfer_function)


class _DefaultsOf:
    """What :meth:`Scene.resolved` needs of a volume, computing the value range
    only when the transfer function is left to the default."""

    def __init__(self, volume: Any) -> None:
        self.volume = volume
        self.bounds = volume.bounds
        self.name = repr(volume)

    @property
    def value_range(self):
        return self.volume.value_range

    @property
    def modality(self):
        return self.volume.modality

    def histogram(self, bins: int):
        return self.volume.histogram(bins)


def default_transfer_function(volume: Volume) -> TransferFunction:
    """The default: the data-aware one of :meth:`TransferFunction.default_for`."""
    return TransferFunction.default_for(volume)


def _scene_of(camera, tf, width, height, **settings) -> Scene:
    if isinstance(tf, (list, tuple)):  # one transfer function per channel
        tf = ChannelTransfer(tf)
    if camera is not None and not isinstance(camera, Camera):
        raise SceneError(f"camera must be a diaphane.Camera, got {type(camera).__name__}")
    return Scene(camera, tf, width, height, **settings)


def render_partial(volume: Volume | Brick, camera: Camera, tf: TransferFunction, width: int, height: int,
                   *, step: float = 0.5, method: str = "composite", shading: Any = False,
                   early_termination: Any = 0.99, crop: Any = None, crop_space: str = "world",
                   clip_planes: Any = None, rect: Sequence[int] | None = None, renderer: str = "cpu",
                   jitter: bool = False, preintegrated: bool = False, **options: Any) -> Partial:
    """Render ``volume`` (a whole :class:`Volume` or one :class:`Brick`) into ``rect``.

    No transfer function default here: for bricks it must come from the whole
    volume (DESIGN §2), so the caller passes it.  ``options``: ``threads``,
    ``tile``, ``skipping``, ``progress``, ``gpu_budget``, ``gpu_format``, ``brick_budget``.
    """
    if not isinstance(camera, Camera):
        raise SceneError(f"camera must be a diaphane.Camera, got {type(camera).__name__}")
    if not isinstance(tf, (TransferFunction, ChannelTransfer, list, tuple)):
        raise SceneError(f"tf must be a diaphane.TransferFunction, got {type(tf).__name__}")
    scene = _scene_of(camera, tf, width, height, step=step, method=method, shading=shading,
                      early_termination=early_termination, crop=crop, crop_space=crop_space,
                      clip_planes=clip_planes, renderer=renderer,
                      jitter=jitter, preintegrated=preintegrated)
    return render_scene_partial(volume, scene, rect=rect, **options)


def render(volume: Volume, camera: Camera | None = None, tf: TransferFunction | None = None,
           width: int = 512, height: int = 512, step: float = 0.5, method: str = "composite",
           shading: Any = False, early_termination: Any = 0.99, *, crop: Any = None,
           crop_space: str = "world", clip_planes: Any = None, rect: Sequence[int] | None = None, threads: int | None = None,
           tile: Sequence[int] | None = None, skipping: bool = True,
           progress: Callable[[int, int], Any] | None = None, renderer: str = "cpu",
           gpu_budget: int | None = None, gpu_format: str | None = None, gpu_device: Any = None,
           unit_distance: Any = None, scene: Scene | None = None, level: int = 0,
           memory_budget: int | None = None, brick_budget: int | None = None, jitter: bool = False,
           preintegrated: bool = False) -> Image:
    """Render a volume (or a :class:`~diaphane.Mesh`, by cell projection).

    Parameters
    ----------
    volume : Volume
    camera : Camera, optional
        Defaults to ``Camera.fit(volume, aspect=width / height)``.
    tf : TransferFunction, optional
        Defaults to :meth:`TransferFunction.default_for` the volume: its background
        peaks transparent, a gentle ramp over robust percentiles of the rest.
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
    clip_planes : list of (point, normal), optional
        Up to six world-space planes; a sample is kept when it lies on the
        non-negative side of every one (``normal · (p - point) >= 0``).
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
    renderer : ``"cpu"``, ``"gpu"``, ``"gpu-slices"``, ``"projection"`` or ``"auto"``
        The backend (``auto``: a GPU adapter when one exists).  The GPU renders
        the same image within the tolerance stated in ``docs/gpu.md``;
        ``gpu-slices`` is view-aligned texture slicing, for comparison;
        ``projection`` renders the voxel cells by cell projection
        (``docs/meshes.md``); meshes always render by cell projection.
    unit_distance : float, optional
        Meshes: the world length the opacity is given for (default: the
        median edge length).
    gpu_budget : int, optional
        Bytes of GPU memory the volume may use; a larger volume is rendered in
        bricks that are uploaded, rendered and evicted as needed.
    gpu_format : str, optional
        Force the texture format (``r8unorm``, ``r16unorm``, ``r16snorm``, ``r32float``).
    gpu_device : int or ``"auto"``, optional
        The GPU adapter (``auto``: by the process's local rank; see
        :mod:`diaphane.render.gpu_device`).
    jitter : bool
        Shift each ray's samples by a per-pixel fraction of a step (DESIGN §6):
        the wood-grain rings of a fixed lattice become fine noise.
    preintegrated : bool
        Composite the segments between samples through a pre-integrated
        transfer function (composite, CPU only), the value taken linear between
        samples: on smooth data a step of one voxel then beats plain sampling at
        half a voxel; across sharp edges it does not (benches/README.md).
    brick_budget : int, optional
        Bytes the CPU renderer's bricked copy of the volume may take (default
        2 GiB, or ``DIAPHANE_BRICK_BUDGET``; 0: never).  The copy is built at a
        volume's second render and changes no pixel, only speed.  With it, from
        a transfer function's second render on, composite renders keep a mask
        of the cells that can reach its opaque values (one bit per cell, 1/38
        of the copy) that lets the renderer reject runs of samples without
        loading their voxels (``stats["visible_cells"]``).
    scene : Scene, optional
        All the settings at once; the keyword settings above are then ignored.
    level : int
        Level of the data's pyramid to sample (0: full resolution; an OME-Zarr
        store's levels, or levels computed from an in-memory volume).
    memory_budget : int, optional
        Bytes of voxels to hold at once: render out of core, brick by brick from
        the volume's chunked source (``volume`` may then be a source, e.g.
        ``open_source("big.zarr")``); early termination is per brick, so with
        it off the image is the in-core image.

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
    if scene is None:
        scene = _scene_of(camera, tf, width, height, step=step, method=method, shading=shading,
                          early_termination=early_termination, crop=crop, crop_space=crop_space,
                          clip_planes=clip_planes, renderer=renderer,
                          unit_distance=unit_distance, level=level, jitter=jitter,
                          preintegrated=preintegrated)
    elif level:
        scene = scene.replace(level=level)
    if memory_budget is not None:
        from ..drivers.single import SingleDriver
        from ..transport import SelfComm
        data = volume.source if isinstance(volume, Volume) and volume.source is not None else volume
        with SingleDriver(SelfComm(), data, memory_budget=int(memory_budget), threads=threads,
                          renderer=None if renderer == "cpu" else renderer) as driver:
            return driver.frame(scene)
    return render_scene(volume, scene, rect=rect, threads=threads, tile=tile, skipping=skipping,
                        progress=progress, gpu_budget=gpu_budget, gpu_format=gpu_format, gpu_device=gpu_device,
                        brick_budget=brick_budget)

"""The renderer backends: one table.

Every backend renders the same backend-neutral scene (camera, transfer
function, lattice step, method, the target's data and owned box, the image
rectangle) into a partial image.  The ray casters (``cpu``, ``gpu``) are rows
of the binding's own table too (``_native.backends()``, dispatched in
``crates/diaphane-py/src/backends.rs``; a test checks the two agree);
``projection`` is cell projection (meshes, and a regular volume's voxel cells:
``diaphane.mesh``).  ``auto`` picks the first available row of
:data:`AUTO_ORDER` that renders the target.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from ..errors import GpuUnavailable, SceneError
from ..model.image import Partial


def _gpu_reason() -> str | None:
    from .. import _native
    try:
        _native.gpu_info()
        return None
    except GpuUnavailable as exc:
        return str(exc)


def _ray_cast(name: str) -> Callable[..., Partial]:
    def render(target, scene, **options) -> Partial:
        from .api import ray_cast
        return ray_cast(target, scene, name, **options)
    return render


def _projection(target, scene, **options) -> Partial:
    from ..mesh.render import project_partial
    return project_partial(target, scene, **options)


@dataclass(frozen=True)
class Backend:
    name: str
    description: str
    #: why the backend cannot run here (None: it can)
    unavailable: Callable[[], str | None]
    #: ``render(target, scene, rect=..., threads=..., ...) -> Partial``
    render: Callable[..., Partial]
    #: the binding's row this backend is (None: not a binding ray caster)
    native: str | None
    #: renders meshes (not only volumes)
    meshes: bool = False


BACKENDS: dict[str, Backend] = {b.name: b for b in (
    Backend("cpu", "the Rust ray caster on every core (AVX2 / AVX-512 chosen at run time)", lambda: None,
            _ray_cast("cpu"), "cpu"),
    Backend("gpu", "wgpu compute shaders (Vulkan, Metal, DX12; Mesa's lavapipe without a GPU), bricked "
            "within a memory budget", _gpu_reason, _ray_cast("gpu"), "gpu"),
    Backend("gpu-slices", "view-aligned texture slicing in a wgpu render pipeline, on the same bricks "
            "(for comparison with GPU ray casting: docs/gpu.md)", _gpu_reason, _ray_cast("gpu-slices"), "gpu-slices"),
    Backend("projection", "cell projection in visibility order (meshes; a volume's voxel cells as tetrahedra)",
            lambda: None, _projection, None, meshes=True),
)}

AUTO_ORDER = ("gpu", "cpu")

RENDERERS = tuple(BACKENDS) + ("auto",)


def gpu_info(device: int | None = None) -> dict | None:
    """GPU adapter ``device``'s description (default: the first), or None when
    there is none (the reason is in :func:`gpu_unavailable_reason`)."""
    from .. import _native
    try:
        return _native.gpu_info(device)
    except GpuUnavailable:
        return None


def gpu_unavailable_reason() -> str | None:
    return BACKENDS["gpu"].unavailable()


def resolve_renderer(name: str, target: Any = None) -> str:
    """A backend name from ``cpu``, ``gpu``, ``gpu-slices``, ``projection`` or ``auto``
    (the first available of :data:`AUTO_ORDER`); a named backend that cannot run
    here is an error saying why.  Meshes render by cell projection (``cpu`` and
    ``auto`` mean it for them)."""
    key = str(name).strip().lower()
    if key not in RENDERERS:
        raise SceneError(f"renderer must be one of {', '.join(RENDERERS)}, got {name!r}")
    if target is not None and _is_mesh(target):
        if key in ("cpu", "auto", "projection"):
            return "projection"
        raise SceneError(f"meshes render by cell projection on the CPU; renderer {name!r} is for volumes")
    if key == "auto":
        return next(b for b in AUTO_ORDER if BACKENDS[b].unavailable() is None)
    reason = BACKENDS[key].unavailable()
    if reason is not None:
        raise GpuUnavailable(f"--renderer {key}: {reason}")
    return key


def _is_mesh(target: Any) -> bool:
    from ..mesh import Mesh
    return isinstance(target, Mesh)

"""The renderer backends: one table.

Every backend renders the same backend-neutral scene (camera, baked transfer
function, lattice step, method, brick, image rectangle) into a partial image;
the Rust binding dispatches on the row's ``native`` name through the core's
backend interface (``crates/diaphane-core/src/backend.rs``).  ``auto`` picks
the first available row in :data:`AUTO_ORDER`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from ..errors import GpuUnavailable, SceneError


def _gpu_reason() -> str | None:
    from .. import _native
    try:
        _native.gpu_info()
        return None
    except GpuUnavailable as exc:
        return str(exc)


@dataclass(frozen=True)
class Backend:
    name: str
    description: str
    #: why the backend cannot run here (None: it can)
    unavailable: Callable[[], str | None]
    #: what the binding's ``render`` takes as ``renderer``
    native: str


BACKENDS: dict[str, Backend] = {b.name: b for b in (
    Backend("cpu", "the Rust ray caster on every core (AVX2 / AVX-512 chosen at run time)", lambda: None, "cpu"),
    Backend("gpu", "wgpu compute shaders (Vulkan, Metal, DX12; Mesa's lavapipe without a GPU), bricked "
            "within a memory budget", _gpu_reason, "gpu"),
    Backend("gpu-slices", "view-aligned texture slicing in a wgpu render pipeline, on the same bricks "
            "(for comparison with GPU ray casting: docs/gpu.md)", _gpu_reason, "gpu-slices"),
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


def resolve_renderer(name: str) -> str:
    """A backend name from ``cpu``, ``gpu``, ``gpu-slices`` or ``auto`` (the first available of
    :data:`AUTO_ORDER`); a named backend that cannot run here is an error saying why."""
    key = str(name).strip().lower()
    if key == "auto":
        return next(b for b in AUTO_ORDER if BACKENDS[b].unavailable() is None)
    if key not in BACKENDS:
        raise SceneError(f"renderer must be one of {', '.join(RENDERERS)}, got {name!r}")
    reason = BACKENDS[key].unavailable()
    if reason is not None:
        raise GpuUnavailable(f"--renderer {key}: {reason}")
    return key

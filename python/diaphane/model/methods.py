"""The render methods, read from the registry in the Rust core (``METHODS`` in
``crates/diaphane-core/src/scene/methods.rs``): name, aliases, the kind of
partial image (``color`` or ``scalar``), the blend operator and whether the
method uses opacity (and so shading)."""

from __future__ import annotations

from functools import lru_cache

from ..errors import SceneError


@lru_cache(maxsize=1)
def _registry() -> tuple[dict, ...]:
    from .. import _native
    return tuple(_native.methods())


def method_names() -> list[str]:
    """Names of the render methods, from the registry in the Rust core."""
    return [m["name"] for m in _registry()]


def method_info(name: str) -> dict:
    """Registry entry of a method (by name or alias)."""
    key = str(name).strip().lower()
    for m in _registry():
        if key == m["name"] or key in m["aliases"]:
            return dict(m)
    raise SceneError(f"unknown render method {name!r}; choose one of {', '.join(method_names())}")

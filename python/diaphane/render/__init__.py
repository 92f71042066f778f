"""Rendering one volume, or one brick of it, into an image or a partial image,
through the backend table (:mod:`.backends`)."""

from __future__ import annotations

from ..model.image import Partial
from ..model.methods import method_info, method_names
from ..model.scene import Shading
from .api import (TASK_SHAPES, default_transfer_function, execution_profile, finish, render, render_partial,
                  render_scene, render_scene_partial, task_shape)
from .backends import BACKENDS, RENDERERS, gpu_info, gpu_unavailable_reason, resolve_renderer

__all__ = ["BACKENDS", "Partial", "RENDERERS", "Shading", "TASK_SHAPES", "default_transfer_function",
           "execution_profile", "finish", "gpu_info", "gpu_unavailable_reason", "method_info", "method_names",
           "render", "render_partial", "render_scene", "render_scene_partial", "resolve_renderer", "task_shape"]

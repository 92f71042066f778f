"""diaphane: parallel and distributed direct volume rendering.

>>> import diaphane
>>> vol = diaphane.datasets.marschner_lobb(64)
>>> cam = diaphane.Camera.fit(vol, azimuth=30, elevation=20)
>>> tf = diaphane.TransferFunction.preset("viridis", vol.value_range)
>>> img = diaphane.render(vol, cam, tf, 256, 256)
>>> img.save("ml.png")  # doctest: +SKIP
"""

from __future__ import annotations

from . import datasets
from .errors import DataError, DiaphaneError, SceneError
from .io import open_volume
from .mesh import Mesh, open_mesh
from .model import (Brick, Camera, ChannelTransfer, Domain, Image, Labels, MultiChannel, Scene, Shading,
                    TransferFunction, Volume, method_names)
from .render import render, render_partial
from .view.jupyter import Viewer

__version__ = "0.1.0"

__all__ = [
    "Brick", "Camera", "ChannelTransfer", "DataError", "DiaphaneError", "Domain", "Image", "Labels", "Mesh",
    "MultiChannel", "Scene", "SceneError", "Shading",
    "TransferFunction", "Viewer", "Volume", "datasets", "method_names", "open_mesh", "open_volume", "render",
    "render_partial",
]

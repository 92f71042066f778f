"""The values a frame is made of: volumes and their domains, cameras, transfer
functions and colour maps, scenes, images.  Nothing here renders or talks to
other ranks; everything else builds on these."""

from .camera import Camera
from .channels import ChannelTransfer, Labels, MultiChannel
from .image import Image, Partial
from .methods import method_info, method_names
from .scene import Scene, Shading
from .transfer import TransferFunction
from .volume import Brick, Domain, Volume

__all__ = ["Brick", "Camera", "ChannelTransfer", "Domain", "Labels", "MultiChannel", "Image", "Partial", "Scene", "Shading", "TransferFunction", "Volume",
           "method_info", "method_names"]

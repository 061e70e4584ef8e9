"""The paper's networks as plain nn.Modules built on mfdgeo.ops (no torchvision)."""

from .decoders import DepthDecoder, PoseDecoder
from .fusion import MultiScaleFusion
from .hrnet import HRNet18Encoder
from .layers import BFLOAT16_WARNING, cpu_has_bfloat16, use_bfloat16
from .manydepth import load_manydepth, save_manydepth
from .multiframe import MultiFrameDepthNet
from .pose import PoseNet
from .pretrained import imagenet_state, init_from_imagenet
from .resnet import ResNet18Encoder
from .teacher import SingleFrameDepthNet

__all__ = [
    "DepthDecoder",
    "HRNet18Encoder",
    "MultiFrameDepthNet",
    "MultiScaleFusion",
    "PoseDecoder",
    "PoseNet",
    "ResNet18Encoder",
    "SingleFrameDepthNet",
    "imagenet_state",
    "init_from_imagenet",
    "load_manydepth",
    "save_manydepth",
    "use_bfloat16",
    "cpu_has_bfloat16",
    "BFLOAT16_WARNING",
]

"""Single-frame depth network: the teacher of the multi-frame network."""

from __future__ import annotations

import os

import torch
from torch import nn

from .decoders import DepthDecoder
from .hrnet import HRNet18Encoder
from .layers import bfloat16_region
from .pretrained import init_from_imagenet, read_checkpoint
from .resnet import ResNet18Encoder


class SingleFrameDepthNet(nn.Module):
    """Monodepth2's depth network with a ``"resnet18"`` encoder (the paper's
    ablation, ManyDepth's teacher; disparities at scales 0-3) or an
    ``"hrnet18"`` encoder (the paper's consistent teacher; single-scale
    disparity, as the paper trains it). ``weights``: an ImageNet state dict
    or file of the encoder (torchvision's resnet18, timm's hrnet_w18;
    :mod:`mfdgeo.models.pretrained`).

    forward(images [B, 3, H, W]) -> {("disp", s): [B, 1, H / 2**s, W / 2**s]}.
    """

    def __init__(self, backbone: str = "hrnet18", scales=None, weights=None):
        super().__init__()
        if backbone == "resnet18":
            self.encoder = ResNet18Encoder(weights=weights)
            scales = (0, 1, 2, 3) if scales is None else scales
        elif backbone == "hrnet18":
            self.encoder = HRNet18Encoder()
            if weights is not None:  # timm's / the official HRNet-W18 ImageNet layout
                source = None
                if isinstance(weights, (str, os.PathLike)):
                    weights, source = read_checkpoint(weights), str(weights)
                init_from_imagenet(self.encoder, weights, source)
            scales = (0,) if scales is None else scales
        else:
            raise ValueError(
                f"SingleFrameDepthNet: argument 'backbone' must be 'resnet18' or 'hrnet18', "
                f"got {backbone!r}"
            )
        self.backbone = backbone
        self.decoder = DepthDecoder(self.encoder.num_ch_enc, scales)

    def forward(self, images: torch.Tensor) -> dict:
        with bfloat16_region(self, images):
            return self.decoder(self.encoder(images))

"""ResNet-18 encoder with torchvision's parameter names (Monodepth2's
ResnetEncoder), single- or multi-image."""

from __future__ import annotations

import os

import torch
from torch import nn

from .layers import IMAGENET_MEAN, IMAGENET_STD, check_size, residual_layer
from .pretrained import init_from_imagenet, read_checkpoint


class ResNet18Encoder(nn.Module):
    """ResNet-18 without its classifier, returning Monodepth2's five features.

    Parameter names and shapes are torchvision's ``resnet18`` (``conv1``,
    ``bn1``, ``layer1`` .. ``layer4``; no ``fc``), so a torchvision checkpoint
    loads with :meth:`load_pretrained`. ``num_input_images > 1`` stacks frames
    on the channel axis (the pose network's ``3 n`` input channels).

    forward(images [B, 3 n, H, W] in [0, 1], H and W divisible by 32) ->
    features at 1/2, 1/4, 1/8, 1/16, 1/32 with ``num_ch_enc`` =
    [64, 64, 128, 256, 512] channels.
    """

    num_ch_enc = (64, 64, 128, 256, 512)

    def __init__(self, num_input_images: int = 1, weights: str | os.PathLike | None = None):
        super().__init__()
        self.num_input_images = num_input_images
        self.conv1 = nn.Conv2d(3 * num_input_images, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = residual_layer(64, 64, 2, 1)
        self.layer2 = residual_layer(64, 128, 2, 2)
        self.layer3 = residual_layer(128, 256, 2, 2)
        self.layer4 = residual_layer(256, 512, 2, 2)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        if weights is not None:
            self.load_pretrained(weights)

    def load_pretrained(self, state_dict_or_path) -> None:
        """Loads a torchvision ``resnet18`` state dict (or a local file of one;
        never a download) with :func:`mfdgeo.models.pretrained.init_from_imagenet`:
        ``fc.*`` is dropped; for several input images the 3-channel ``conv1``
        weights are repeated and divided by their number, as Monodepth2 does;
        a partial or wrong file is refused (ValueError naming the keys)."""
        state, source = state_dict_or_path, None
        if isinstance(state, (str, os.PathLike)):
            state, source = read_checkpoint(state), str(state)
        init_from_imagenet(self, state, source)

    def stem(self, images: torch.Tensor) -> torch.Tensor:
        """The 1/2-resolution feature (conv1, bn1, relu) of normalised images."""
        return self.relu(self.bn1(self.conv1((images - IMAGENET_MEAN) / IMAGENET_STD)))

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        check_size(type(self).__name__, images)
        f0 = self.stem(images)
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        return [f0, f1, f2, f3, self.layer4(f3)]

"""The multi-scale feature fusion block of Sec. 3.2.2."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .layers import conv_bn_relu, residual_layer

# Widths of F_12 and F_32. The cost volume's work is linear in the channels it
# matches, so F_ms = F_2 (64) + F_12 + F_32 = 128 channels costs twice
# ManyDepth's 64; each extra group gets half of F_2's width, the paper's
# "different scales in different groups" at equal weight.
F12_CHANNELS = 32
F32_CHANNELS = 32


class MultiScaleFusion(nn.Module):
    """F_12 = Convs(Convs(F_1) + F_2), F_32 = Up(ResBlock(F_2)),
    F_ms = F_2 + F_12 + F_32 (+ is concatenation).

    Convs(F_1) is a strided 3x3 conv + BN + ReLU from 1/2 to 1/4; the outer
    Convs a 3x3 conv + BN + ReLU; ResBlock two ResNet-18 layer2-style residual
    blocks (the first with stride 2) at 1/8, upsampled bilinearly to 1/4.

    forward(f1 [B, c1, H/2, W/2], f2 [B, c2, H/4, W/4]) -> [B, out_channels, H/4, W/4].
    """

    def __init__(
        self, c1: int = 64, c2: int = 64, c12: int = F12_CHANNELS, c32: int = F32_CHANNELS
    ):
        super().__init__()
        self.down = conv_bn_relu(c1, c12, stride=2)
        self.merge = conv_bn_relu(c12 + c2, c12)
        self.coarse = residual_layer(c2, c32, blocks=2, stride=2)
        self.out_channels = c2 + c12 + c32

    def forward(self, f1: torch.Tensor, f2: torch.Tensor) -> torch.Tensor:
        f12 = self.merge(torch.cat([self.down(f1), f2], dim=1))
        f32 = F.interpolate(
            self.coarse(f2), size=f2.shape[-2:], mode="bilinear", align_corners=False
        )
        return torch.cat([f2, f12, f32], dim=1)

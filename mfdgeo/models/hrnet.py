"""HRNet-18 (W18) encoder for the consistent teacher (Sec. 3.3.2, 4.2.2)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .layers import IMAGENET_MEAN, IMAGENET_STD, BasicBlock, Bottleneck, check_size, conv_bn_relu

WIDTHS = (18, 36, 72, 144)  # W18: branch widths at 1/4, 1/8, 1/16, 1/32
MODULES = (1, 4, 3)  # HRNet modules in stages 2, 3, 4
BLOCKS = 4  # BasicBlocks per branch per module


class FuseLayer(nn.Module):
    """HRNet's multi-resolution fusion: every output branch sums all inputs,
    brought to its resolution (1x1 conv + nearest upsampling from coarser
    branches, strided 3x3 convs from finer ones), then ReLU."""

    def __init__(self, widths: tuple[int, ...]):
        super().__init__()
        self.paths = nn.ModuleList()
        for i, out_width in enumerate(widths):
            row = nn.ModuleList()
            for j, in_width in enumerate(widths):
                if j == i:
                    row.append(nn.Identity())
                elif j > i:
                    row.append(
                        nn.Sequential(
                            nn.Conv2d(in_width, out_width, 1, bias=False), nn.BatchNorm2d(out_width)
                        )
                    )
                else:
                    steps = [conv_bn_relu(in_width, in_width, 2) for _ in range(i - j - 1)]
                    steps.append(
                        nn.Sequential(
                            nn.Conv2d(in_width, out_width, 3, 2, 1, bias=False),
                            nn.BatchNorm2d(out_width),
                        )
                    )
                    row.append(nn.Sequential(*steps))
            self.paths.append(row)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, xs: list[torch.Tensor]) -> list[torch.Tensor]:
        outs = []
        for i, row in enumerate(self.paths):
            total = xs[i]
            for j, path in enumerate(row):
                if j == i:
                    continue
                y = path(xs[j])
                if j > i:
                    y = F.interpolate(y, size=xs[i].shape[-2:], mode="nearest")
                total = total + y
            outs.append(self.relu(total))
        return outs


class HRModule(nn.Module):
    """Parallel branches of BasicBlocks, then a fusion."""

    def __init__(self, widths: tuple[int, ...]):
        super().__init__()
        self.branches = nn.ModuleList(
            nn.Sequential(*[BasicBlock(w, w) for _ in range(BLOCKS)]) for w in widths
        )
        self.fuse = FuseLayer(widths)

    def forward(self, xs):
        return self.fuse([branch(x) for branch, x in zip(self.branches, xs, strict=True)])


class HRNet18Encoder(nn.Module):
    """HRNet-W18: a stem to 1/4, stage 1 (4 Bottlenecks, 256 channels), then
    stages of 2, 3 and 4 parallel branches (18, 36, 72, 144 channels at 1/4 ..
    1/32) with 1, 4 and 3 modules of repeated multi-resolution fusion.

    forward(images [B, 3, H, W] in [0, 1], H and W divisible by 32) ->
    features at 1/2 (the stem's first conv, 64 channels), 1/4, 1/8, 1/16 and
    1/32 (the final branches): ``num_ch_enc`` = [64, 18, 36, 72, 144], the
    layout Monodepth2's depth decoder takes.

    ImageNet weights: the structure (and every tensor shape) is timm's
    ``hrnet_w18`` = the official HRNet image-classification release's
    HRNetV2-W18 (``hrnetv2_w18_imagenet_pretrained.pth``; timm's
    ``hrnetv2_w18-8cb57bb9.pth`` has the same keys) without the
    classification head, but the module names differ: ``conv1.0``/``conv1.1``
    are their ``conv1``/``bn1`` (``conv2.*`` likewise ``conv2``/``bn2``),
    ``transitions.<s>`` their ``transition<s+1>`` (a new branch one level
    deeper: ``transition<s+1>.<b>.0.*``), ``stages.<s>`` their
    ``stage<s+2>`` and ``fuse.paths`` their ``fuse_layers``;
    :func:`mfdgeo.models.pretrained.hrnet_key_map` is the map and
    :func:`~mfdgeo.models.pretrained.init_from_imagenet` loads such a file.
    """

    num_ch_enc = (64,) + WIDTHS

    def __init__(self):
        super().__init__()
        self.conv1 = conv_bn_relu(3, 64, 2)
        self.conv2 = conv_bn_relu(64, 64, 2)
        self.layer1 = nn.Sequential(Bottleneck(64, 64), *[Bottleneck(256, 64) for _ in range(3)])
        self.transitions = nn.ModuleList()
        self.stages = nn.ModuleList()
        previous = (256,)
        for n_branches, n_modules in zip((2, 3, 4), MODULES, strict=True):
            widths = WIDTHS[:n_branches]
            new = nn.ModuleList()
            for b, width in enumerate(widths):
                if b < len(previous):
                    # Existing branch: adapt the width if it changed (only 256 -> 18).
                    same = previous[b] == width
                    new.append(nn.Identity() if same else conv_bn_relu(previous[b], width))
                else:  # new, coarser branch from the coarsest existing one
                    new.append(conv_bn_relu(previous[-1], width, 2))
            self.transitions.append(new)
            self.stages.append(nn.Sequential(*[HRModule(widths) for _ in range(n_modules)]))
            previous = widths

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        check_size(type(self).__name__, images)
        half = self.conv1((images - IMAGENET_MEAN) / IMAGENET_STD)
        xs = [self.layer1(self.conv2(half))]
        for transition, stage in zip(self.transitions, self.stages, strict=True):
            xs = [t(xs[min(b, len(xs) - 1)]) for b, t in enumerate(transition)]
            xs = stage(xs)
        return [half, *xs]

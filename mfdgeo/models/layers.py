"""Building blocks shared by the networks."""

from __future__ import annotations

import torch
from torch import nn

IMAGENET_MEAN, IMAGENET_STD = 0.45, 0.225  # Monodepth2's input normalisation


def bfloat16_region(module: nn.Module, like: torch.Tensor):
    """Autocast to bfloat16 on ``like``'s device where ``module.autocast_bfloat16``
    is set (:func:`use_bfloat16`): the convolutions run in bfloat16, outputs that
    leave the network (disparities, poses, cost-volume inputs) are float32."""
    enabled = getattr(module, "autocast_bfloat16", False)
    return torch.autocast(like.device.type, dtype=torch.bfloat16, enabled=enabled)


def at_least_float32(x: torch.Tensor) -> torch.Tensor:
    """bfloat16 / float16 -> float32; float32 and float64 as they are."""
    return x.to(torch.promote_types(x.dtype, torch.float32))


def float32_head(layer: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``layer(x)`` in float32 (or float64, for a float64 network) even inside
    a bfloat16 region: the last layer of a head, whose output is a disparity
    or a pose."""
    with torch.autocast(x.device.type, enabled=False):
        return layer(at_least_float32(x))


def use_bfloat16(net: nn.Module, enabled: bool = True) -> nn.Module:
    """Runs ``net`` (a network of this package) under bfloat16 autocast, its
    heads in float32; the weights stay float32 (mixed precision)."""
    net.autocast_bfloat16 = enabled
    return net


def cpu_has_bfloat16() -> bool:
    """Whether this CPU has bfloat16 instructions (AMX or AVX-512 BF16), with
    which oneDNN runs bfloat16 convolutions natively. Without them bfloat16
    is emulated: ``predict --precision bfloat16`` ran 50x slower than float32
    on an AVX2 machine."""
    try:
        with open("/proc/cpuinfo") as info:
            flags = info.read()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


BFLOAT16_WARNING = (
    "this CPU has no bfloat16 instructions (AMX or AVX-512 BF16): bfloat16 runs emulated, "
    "tens of times slower than float32"
)


def check_size(name: str, image: torch.Tensor, multiple: int = 32) -> None:
    """Encoders halve the resolution five times: H and W must divide by 32."""
    if image.dim() != 4 or image.shape[-1] % multiple or image.shape[-2] % multiple:
        raise ValueError(
            f"{name}: input must be [B, C, H, W] with H and W divisible by {multiple}, "
            f"got {list(image.shape)}"
        )


class BasicBlock(nn.Module):
    """ResNet's two-conv residual block (torchvision's parameter names)."""

    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(
                nn.Conv2d(inplanes, planes, 1, stride, bias=False), nn.BatchNorm2d(planes)
            )

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + identity)


class Bottleneck(nn.Module):
    """ResNet's 1x1-3x3-1x1 block with 4x expansion (HRNet's first stage)."""

    expansion = 4

    def __init__(self, inplanes: int, planes: int):
        super().__init__()
        width = planes * self.expansion
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, width, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if inplanes != width:
            self.downsample = nn.Sequential(
                nn.Conv2d(inplanes, width, 1, bias=False), nn.BatchNorm2d(width)
            )

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return self.relu(self.bn3(self.conv3(out)) + identity)


def residual_layer(inplanes: int, planes: int, blocks: int, stride: int) -> nn.Sequential:
    """``blocks`` BasicBlocks, the first with ``stride`` (a ResNet layer)."""
    layers = [BasicBlock(inplanes, planes, stride)]
    layers += [BasicBlock(planes, planes) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


class Conv3x3(nn.Module):
    """Reflection-padded 3x3 convolution (Monodepth2)."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(in_channels, out_channels, 3)

    def forward(self, x):
        return self.conv(self.pad(x))


class ConvBlock(nn.Module):
    """Conv3x3 + ELU (Monodepth2's decoder block)."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = Conv3x3(in_channels, out_channels)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x):
        return self.nonlin(self.conv(x))


def conv_bn_relu(in_channels: int, out_channels: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, 3, stride, 1, bias=False),
        nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
    )

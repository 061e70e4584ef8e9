"""The multi-frame depth network of Sec. 3.2 (ManyDepth's structure with the
multi-scale feature fusion block)."""

from __future__ import annotations

import torch
from torch import nn

import mfdgeo.ops as ops
from mfdgeo.geometry import BINNINGS, depth_bins, scale_intrinsics

from .decoders import DepthDecoder
from .fusion import F12_CHANNELS, F32_CHANNELS, MultiScaleFusion
from .layers import at_least_float32, bfloat16_region, check_size
from .resnet import ResNet18Encoder


def cost_volume_bins(
    min_depth, max_depth, num_bins: int, batch: int, like: torch.Tensor, mode: str = "linear"
) -> torch.Tensor:
    """[B, D] bins of :func:`mfdgeo.geometry.depth_bins` (Eq. 6, or inverse)
    in ``like``'s dtype and device, from floats or [B] tensors."""
    return depth_bins(min_depth, max_depth, num_bins, mode, like=like).expand(batch, num_bins)


class MultiFrameDepthNet(nn.Module):
    """ResNet-18 split in two around a plane-sweep cost volume.

    N_f (conv1 .. layer1) encodes target and source frames to F_1 (1/2) and
    F_2 (1/4, 64 channels). The fusion block turns them into F_ms (Sec. 3.2.2),
    the texture feature of the network: it is matched against the source
    views' F_ms over ``num_depth_bins`` linear bins (Eq. 6) and also enters
    the reduce convolution beside the cost volume. ``fusion=False`` puts F_2
    in both places, exactly as ManyDepth. The cost volume, after ManyDepth's
    post-processing (missing bins filled, volume zeroed where not every bin
    was valid), is concatenated with the texture feature, reduced to 64
    channels (3x3 conv + ReLU) and passed through N_e (layer2 .. layer4) and
    Monodepth2's decoder, whose 1/4-resolution skip is the pre-matching F_2
    (ManyDepth hands its decoder ``layer1``'s output).

    ImageNet initialisation (:func:`mfdgeo.models.pretrained.init_from_imagenet`
    of this network) fills ``encoder`` (conv1, bn1, layer1 before the cost
    volume, layer2 .. layer4 after it) from one torchvision ResNet-18 file,
    as ManyDepth's ``ResnetEncoderMatching``; ``reduce`` (its
    ``reduce_conv``), ``fusion`` and ``decoder`` stay random.

    Args:
        fusion_channels: widths of F_12 and F_32 (F_ms has 64 + their sum).
        cost_volume_grad: let gradients flow through the cost volume into the
            feature encoder and the fusion block. ``False`` builds it without
            gradients, as ManyDepth does; the texture features still learn
            through the reduce convolution.
        cost_volume_backend: ``backend`` of :func:`mfdgeo.ops.cost_volume`.
        matching: ``"mfdgeo"`` (the project's rules) or ``"manydepth"``
            (ManyDepth's ``match_features``, to reproduce its checkpoints):
            ``rules`` of :func:`mfdgeo.ops.cost_volume`.
        binning: ``"linear"`` (Eq. 6) or ``"inverse"`` bins (:func:`mfdgeo.geometry.depth_bins`).
        max_bin_scale: the farthest bin is ``max_bin_scale * max_depth``, so
            that a cost volume whose range follows a teacher's depth can still
            say "much farther than the teacher thinks" (cars driving with the
            camera match at depths several times their true one).

    forward(target [B, 3, H, W], sources [B, S, 3, H, W] (or [B, 3, H, W]),
    K [B, 3, 3] at full resolution, T [B, S, 4, 4] target -> source (treated
    as constants; an all-zero T means "no lookup frame" under ManyDepth's
    matching), min_depth_bin, max_depth_bin (the bins' range: floats or
    [B]), zero_cost_volume [B] bool (samples whose cost volume is zeroed: the
    augmentation)) ->
    {("disp", s): [B, 1, H / 2**s, W / 2**s], "lowest_cost": [B, 1, H/4, W/4]
    depth (ManyDepth returns its inverse), "confidence": [B, 1, H/4, W/4] bool}.
    """

    def __init__(
        self,
        num_depth_bins: int = 96,
        fusion: bool = True,
        cost_volume_grad: bool = True,
        cost_volume_backend: str = "auto",
        matching: str = "mfdgeo",
        fusion_channels: tuple[int, int] = (F12_CHANNELS, F32_CHANNELS),
        scales=(0, 1, 2, 3),
        weights=None,
        binning: str = "linear",
        max_bin_scale: float = 1.0,
    ):
        super().__init__()
        if binning not in BINNINGS or not max_bin_scale >= 1:
            raise ValueError(
                f"MultiFrameDepthNet: 'binning' must be one of {BINNINGS} and 'max_bin_scale' "
                f">= 1, got {binning!r} and {max_bin_scale!r}"
            )
        self.binning, self.max_bin_scale = binning, float(max_bin_scale)
        if matching not in ops.COST_VOLUME_RULES:
            raise ValueError(
                f"MultiFrameDepthNet: argument 'matching' must be one of "
                f"{ops.COST_VOLUME_RULES}, got {matching!r}"
            )
        self.num_depth_bins = num_depth_bins
        self.cost_volume_grad = cost_volume_grad
        self.cost_volume_backend = cost_volume_backend
        self.matching = matching
        self.encoder = ResNet18Encoder(weights=weights)
        f2_channels = self.encoder.num_ch_enc[1]
        self.fusion = None
        if fusion:
            c12, c32 = fusion_channels
            self.fusion = MultiScaleFusion(self.encoder.num_ch_enc[0], f2_channels, c12, c32)
        texture_channels = f2_channels if self.fusion is None else self.fusion.out_channels
        self.reduce = nn.Sequential(
            nn.Conv2d(texture_channels + num_depth_bins, f2_channels, 3, 1, 1),
            nn.ReLU(inplace=True),
        )
        self.decoder = DepthDecoder(self.encoder.num_ch_enc, scales)

    def texture_features(self, images: torch.Tensor):
        """N_f and the fusion block: (F_1 [.., 64, H/2, W/2], F_2 [.., 64, H/4, W/4],
        F_ms (F_2 itself without fusion) [.., C, H/4, W/4])."""
        f1 = self.encoder.stem(images)
        f2 = self.encoder.layer1(self.encoder.maxpool(f1))
        return f1, f2, (f2 if self.fusion is None else self.fusion(f1, f2))

    def forward(
        self, target, sources, K, T, min_depth_bin, max_depth_bin, zero_cost_volume=None
    ) -> dict:
        with bfloat16_region(self, target):
            return self._forward(
                target, sources, K, T, min_depth_bin, max_depth_bin, zero_cost_volume
            )

    def _forward(
        self, target, sources, K, T, min_depth_bin, max_depth_bin, zero_cost_volume
    ) -> dict:
        check_size(type(self).__name__, target)
        if sources.dim() == 4:
            sources = sources[:, None]
        B, S = sources.shape[:2]
        if sources.shape[2:] != target.shape[1:]:
            raise ValueError(
                f"{type(self).__name__}: 'sources' must be [B, S, 3, H, W] like 'target' "
                f"{list(target.shape)}, got {list(sources.shape)}"
            )
        f1, f2, texture = self.texture_features(target)
        # Bins, the cost volume and its post-processing in float32 at least
        # (the features may be bfloat16): the kernels take float32 / float64.
        like = at_least_float32(f2)
        max_depth_bin = torch.as_tensor(max_depth_bin, dtype=like.dtype, device=like.device)
        bins = cost_volume_bins(
            min_depth_bin,
            max_depth_bin * self.max_bin_scale,
            self.num_depth_bins,
            B,
            like,
            self.binning,
        )
        K_quarter = scale_intrinsics(K[..., :3, :3], 0.25)
        with torch.set_grad_enabled(self.cost_volume_grad and torch.is_grad_enabled()):
            match_sources = self.texture_features(sources.flatten(0, 1))[2]
            match_sources = match_sources.reshape(B, S, *match_sources.shape[1:])
            match_target = texture if self.cost_volume_grad else texture.detach()
            # The geometry is constant for the volume, as in ManyDepth: no
            # gradient with respect to K, T or the bins is computed.
            cost, count = ops.cost_volume(
                at_least_float32(match_target),
                at_least_float32(match_sources),
                K_quarter.detach(),
                T.detach(),
                bins.detach(),
                rules=self.matching,
                backend=self.cost_volume_backend,
            )
            filled, confidence, lowest_cost = ops.postprocess_cost_volume(
                cost, count, bins, rules=self.matching
            )
        volume = filled * confidence
        if zero_cost_volume is not None:
            volume = volume * (~zero_cost_volume.bool()).to(volume.dtype).reshape(B, 1, 1, 1)
        x = self.reduce(torch.cat([texture, volume], dim=1))
        f3 = self.encoder.layer2(x)
        f4 = self.encoder.layer3(f3)
        outputs = self.decoder([f1, f2, f3, f4, self.encoder.layer4(f4)])
        outputs["lowest_cost"] = lowest_cost
        outputs["confidence"] = confidence
        return outputs

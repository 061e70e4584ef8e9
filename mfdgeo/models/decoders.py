"""Monodepth2's depth and pose decoders."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .layers import Conv3x3, ConvBlock, float32_head

DECODER_CHANNELS = (16, 32, 64, 128, 256)


class DepthDecoder(nn.Module):
    """Monodepth2's decoder: from the 1/32 feature up, at each level a
    ConvBlock, nearest x2 upsampling, the encoder's skip feature, a second
    ConvBlock; a sigmoid disparity at each requested scale.

    forward(features, 5 maps with ``num_ch_enc`` channels at 1/2 .. 1/32) ->
    {("disp", s): [B, 1, H / 2**s, W / 2**s]} for s in ``scales``.
    """

    def __init__(self, num_ch_enc, scales=(0, 1, 2, 3), num_output_channels: int = 1):
        super().__init__()
        self.scales = tuple(scales)
        self.upconv0 = nn.ModuleList()
        self.upconv1 = nn.ModuleList()
        for i in range(4, -1, -1):
            in_channels = num_ch_enc[-1] if i == 4 else DECODER_CHANNELS[i + 1]
            self.upconv0.append(ConvBlock(in_channels, DECODER_CHANNELS[i]))
            skip = num_ch_enc[i - 1] if i > 0 else 0
            self.upconv1.append(ConvBlock(DECODER_CHANNELS[i] + skip, DECODER_CHANNELS[i]))
        self.dispconv = nn.ModuleDict(
            {str(s): Conv3x3(DECODER_CHANNELS[s], num_output_channels) for s in self.scales}
        )

    def forward(self, features: list[torch.Tensor]) -> dict:
        outputs = {}
        x = features[-1]
        for step, i in enumerate(range(4, -1, -1)):
            x = F.interpolate(self.upconv0[step](x), scale_factor=2, mode="nearest")
            if i > 0:
                x = torch.cat([x, features[i - 1]], dim=1)
            x = self.upconv1[step](x)
            if i in self.scales:
                outputs[("disp", i)] = torch.sigmoid(float32_head(self.dispconv[str(i)], x))
        return outputs


class PoseDecoder(nn.Module):
    """Monodepth2's pose decoder: 1x1 squeeze to 256, two 3x3 convs, a 1x1 to
    6 per predicted frame, spatial mean, times 0.01.

    forward(features of one encoder) -> (axis_angle, translation), each
    [B, num_frames, 3].
    """

    def __init__(self, num_ch_enc, num_frames_to_predict_for: int = 1):
        super().__init__()
        self.num_frames = num_frames_to_predict_for
        self.squeeze = nn.Conv2d(num_ch_enc[-1], 256, 1)
        self.pose0 = nn.Conv2d(256, 256, 3, 1, 1)
        self.pose1 = nn.Conv2d(256, 256, 3, 1, 1)
        self.pose2 = nn.Conv2d(256, 6 * num_frames_to_predict_for, 1)
        self.relu = nn.ReLU()

    def forward(self, features: list[torch.Tensor]):
        out = self.relu(self.squeeze(features[-1]))
        out = self.relu(self.pose0(out))
        out = self.relu(self.pose1(out))
        out = float32_head(self.pose2, out).mean(dim=(2, 3))
        out = 0.01 * out.reshape(-1, self.num_frames, 6)
        return out[..., :3], out[..., 3:]

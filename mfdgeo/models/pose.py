"""Monodepth2's pose network: ResNet-18 on two stacked frames + pose decoder."""

from __future__ import annotations

import torch
from torch import nn

from mfdgeo.geometry import pose_vector_to_matrix

from .decoders import PoseDecoder
from .layers import bfloat16_region
from .resnet import ResNet18Encoder


class PoseNet(nn.Module):
    """forward(target, source, source_offset) -> T [B, 4, 4], the transform
    from the target camera to the source camera (``T_t->s``).

    As Monodepth2, the frames enter in temporal order: for a source before
    the target (``source_offset < 0``) the network sees (source, target) and
    its output is inverted. Only the decoder's first predicted frame is used.
    """

    def __init__(self, weights=None, num_frames_to_predict_for: int = 1):
        super().__init__()
        self.encoder = ResNet18Encoder(num_input_images=2, weights=weights)
        # ManyDepth's decoder predicts 2 frames and uses the first; 1 is enough here.
        self.decoder = PoseDecoder(self.encoder.num_ch_enc, num_frames_to_predict_for)

    def pose_vectors(self, first: torch.Tensor, second: torch.Tensor):
        """Axis-angle and translation [B, 3] each, for frames in temporal order."""
        pair = torch.cat([first, second], dim=1)
        with bfloat16_region(self, pair):
            axis_angle, translation = self.decoder(self.encoder(pair))
        return axis_angle[:, 0], translation[:, 0]

    def forward(
        self, target: torch.Tensor, source: torch.Tensor, source_offset: int
    ) -> torch.Tensor:
        if source_offset == 0:
            raise ValueError("PoseNet: argument 'source_offset' must be non-zero, got 0")
        if source_offset < 0:
            axis_angle, translation = self.pose_vectors(source, target)
            return pose_vector_to_matrix(axis_angle, translation, invert=True)
        axis_angle, translation = self.pose_vectors(target, source)
        return pose_vector_to_matrix(axis_angle, translation, invert=False)

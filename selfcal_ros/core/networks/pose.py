"""Monodepth2 pose decoder: features of a stacked frame pair -> axis-angle + translation."""
from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn as nn


class PoseDecoder(nn.Module):
    """forward(features from a 2-image ResnetEncoder) -> (axisangle (B, F, 3), translation (B, F, 3)).

    squeeze 1x1 -> three convs -> 6 * F channels, averaged over space and scaled by 0.01 so the initial
    motion is near identity.
    """

    def __init__(self, num_ch_enc: Sequence[int], num_frames_to_predict_for: int = 1) -> None:
        super().__init__()
        self.num_frames = num_frames_to_predict_for
        self.squeeze = nn.Conv2d(num_ch_enc[-1], 256, 1)
        self.pose0 = nn.Conv2d(256, 256, 3, 1, 1)
        self.pose1 = nn.Conv2d(256, 256, 3, 1, 1)
        self.pose2 = nn.Conv2d(256, 6 * num_frames_to_predict_for, 1)
        self.relu = nn.ReLU()

    def forward(self, features: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.relu(self.squeeze(features[-1]))
        x = self.relu(self.pose0(x))
        x = self.relu(self.pose1(x))
        x = self.pose2(x).mean((2, 3)) * 0.01
        x = x.view(-1, self.num_frames, 6)
        return x[..., :3], x[..., 3:]

"""Monodepth2-style U-Net depth decoder: sigmoid disparity at up to 4 scales."""
from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from selfcal_ros.core.networks.layers import Conv3x3, ConvBlock

DECODER_CHANNELS = (16, 32, 64, 128, 256)


class DepthDecoder(nn.Module):
    """forward(features: 5 maps from ResnetEncoder) -> {("disp", s): (B, 1, H / 2**s, W / 2**s) in (0, 1)}."""

    def __init__(self, num_ch_enc: Sequence[int], scales: Sequence[int] = (0, 1, 2, 3), use_skips: bool = True) -> None:
        super().__init__()
        self.scales, self.use_skips = tuple(scales), use_skips
        ch = DECODER_CHANNELS
        self.upconv0 = nn.ModuleList()
        self.upconv1 = nn.ModuleList()
        for i in range(5):  # index i produces stride 2**i; built bottom-up from the coarsest features.
            in_ch = num_ch_enc[-1] if i == 4 else ch[i + 1]
            self.upconv0.append(ConvBlock(in_ch, ch[i]))
            skip = num_ch_enc[i - 1] if (use_skips and i > 0) else 0
            self.upconv1.append(ConvBlock(ch[i] + skip, ch[i]))
        self.dispconv = nn.ModuleDict({str(s): Conv3x3(ch[s], 1) for s in self.scales})

    def forward(self, features: list[torch.Tensor]) -> dict[tuple[str, int], torch.Tensor]:
        out: dict[tuple[str, int], torch.Tensor] = {}
        x = features[-1]
        for i in range(4, -1, -1):
            x = self.upconv0[i](x)
            x = F.interpolate(x, scale_factor=2.0, mode="nearest")
            if self.use_skips and i > 0:
                x = torch.cat([x, features[i - 1]], 1)
            x = self.upconv1[i](x)
            if i in self.scales:
                out[("disp", i)] = torch.sigmoid(self.dispconv[str(i)](x))
        return out

"""Training augmentation: colour jitter and horizontal flip (Monodepth2's, each at p = 0.5).

The same draw is applied to all three frames of a triplet, so the photometric loss still compares like with like.
Randomness comes from a numpy Generator the caller seeds per (seed, epoch, sample): a resumed run draws exactly
what an uninterrupted one would, whatever the number of loader workers.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

# RGB -> YIQ; a hue shift is a rotation of the (I, Q) chroma plane.
_RGB2YIQ = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
_YIQ2RGB = torch.linalg.inv(_RGB2YIQ)
_LUMA = torch.tensor([0.299, 0.587, 0.114])


@dataclass(frozen=True)
class Augment:
    """brightness/contrast/saturation: max relative change; hue: max shift in turns; p_*: probabilities.

    flip: set False when cx is learned (a mirrored image has its principal point at W - cx, which the
    IntrinsicNet's single cx cannot represent for both halves of the batch).
    """
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.1
    p_jitter: float = 0.5
    flip: bool = True
    p_flip: float = 0.5

    def __call__(self, frames: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
        """frames (T, 3, H, W) in [0, 1] -> augmented (T, 3, H, W)."""
        if rng.random() < self.p_jitter:
            frames = self.jitter(frames, rng)
        if self.flip and rng.random() < self.p_flip:
            frames = torch.flip(frames, dims=[-1])
        return frames

    def jitter(self, frames: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
        b, c, s = (1.0 + rng.uniform(-m, m) for m in (self.brightness, self.contrast, self.saturation))
        h = rng.uniform(-self.hue, self.hue)
        x = frames * b
        gray = torch.einsum("tchw,c->thw", x, _LUMA)[:, None]
        x = (x - gray.mean(dim=(2, 3), keepdim=True)) * c + gray.mean(dim=(2, 3), keepdim=True)
        gray = torch.einsum("tchw,c->thw", x, _LUMA)[:, None]
        x = gray + (x - gray) * s
        x = _hue_rotate(x, h)
        return x.clamp(0.0, 1.0)


def _hue_rotate(x: torch.Tensor, turns: float) -> torch.Tensor:
    """(T, 3, H, W) RGB -> RGB with hue rotated by `turns` of a full circle (via YIQ)."""
    a = 2.0 * math.pi * turns
    rot = torch.tensor([[1.0, 0.0, 0.0], [0.0, math.cos(a), -math.sin(a)], [0.0, math.sin(a), math.cos(a)]])
    m = (_YIQ2RGB @ rot @ _RGB2YIQ).to(x.dtype)
    return torch.einsum("ij,tjhw->tihw", m, x)

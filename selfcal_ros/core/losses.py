"""Monodepth2 losses: SSIM, photometric error, min-reprojection with auto-masking, edge-aware smoothness."""
from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2
SSIM_WEIGHT = 0.85
# Stands in for +inf on pixels a source cannot see, so the minimum over sources picks another one.
INVALID_LOSS = 1e3


def _box(channels: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(channels, 1, 3, 3) weights of a 3x3 mean, one filter per channel."""
    return torch.full((channels, 1, 3, 3), 1.0 / 9.0, dtype=dtype, device=device)


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """SSIM on 3x3 box windows with reflection padding: x, y (B, C, H, W) -> (B, C, H, W)."""
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    # The five statistics in one 3x3 box filter, as a depthwise convolution: on the CPU it runs fwd + bwd 2.8x
    # faster than avg_pool2d (measured, (4, 15, 98, 322), one thread: 14.6 ms against 40.3 ms), same values.
    z = torch.cat([x, y, x * x, y * y, x * y], 1)
    stats = F.conv2d(z, _box(z.shape[1], z.dtype, z.device), groups=z.shape[1])
    mu_x, mu_y, xx, yy, xy = stats.chunk(5, 1)
    sigma_x = xx - mu_x * mu_x
    sigma_y = yy - mu_y * mu_y
    sigma_xy = xy - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return num / den


def photometric(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """0.85 * (1 - SSIM) / 2 + 0.15 * L1, averaged over channels: (B, 3, H, W) x2 -> (B, 1, H, W)."""
    l1 = (pred - target).abs().mean(1, keepdim=True)
    d = ((1 - ssim(pred, target)) / 2).clamp(0, 1).mean(1, keepdim=True)
    return SSIM_WEIGHT * d + (1 - SSIM_WEIGHT) * l1


def min_reprojection(reprojection: Sequence[torch.Tensor], identity: Sequence[torch.Tensor] | None = None,
                     valid: Sequence[torch.Tensor] | None = None,
                     noise: float = 1e-5) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-pixel minimum over sources, with Monodepth2's auto-mask.

    reprojection: per source (B, 1, H, W) photometric error of the warped source; identity: per source the error
    of the unwarped source (auto-masking; `noise` * randn breaks ties); valid: per source (B, 1, H, W) bool,
    invalid pixels do not take part in the minimum.
    -> (loss (B, 1, H, W), automask (B, 1, H, W) bool: a warped source won, weight (B, 1, H, W): 0 where no
    candidate was valid, so such pixels drop out of the mean).
    """
    rep = torch.cat(list(reprojection), 1)
    if valid is not None:
        ok = torch.cat(list(valid), 1)
        rep = torch.where(ok, rep, torch.full_like(rep, INVALID_LOSS))
    if identity is not None:
        ident = torch.cat(list(identity), 1)
        if noise:
            ident = ident + torch.randn_like(ident) * noise
        loss, idx = torch.cat([ident, rep], 1).min(1, keepdim=True)
        automask = idx >= ident.shape[1]
    else:
        loss, _ = rep.min(1, keepdim=True)
        automask = torch.ones_like(loss, dtype=torch.bool)
    weight = (loss < INVALID_LOSS).to(loss.dtype)
    return loss, automask, weight


def smoothness(disp: torch.Tensor, img: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness of mean-normalised disparity: disp (B, 1, H, W), img (B, 3, H, W) -> scalar."""
    disp = disp / (disp.mean((2, 3), keepdim=True) + 1e-7)
    dx = (disp[..., :, :-1] - disp[..., :, 1:]).abs()
    dy = (disp[..., :-1, :] - disp[..., 1:, :]).abs()
    ix = (img[..., :, :-1] - img[..., :, 1:]).abs().mean(1, keepdim=True)
    iy = (img[..., :-1, :] - img[..., 1:, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def smoothness_weight(scale: int) -> float:
    """DESIGN.md: 1e-3 / 2**scale."""
    return 1e-3 / 2 ** scale

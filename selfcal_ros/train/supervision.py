"""Optional scale-free depth supervision, for synthetic data only (the generator knows the exact depth).

Self-supervision alone needs many GPU-hours to reach accurate depth; a small bundled model trained on 2 CPU
cores cannot get there. The log-depth ratio's per-image standard deviation (Eigen et al. 2014's scale-invariant
error with lambda = 1) constrains the *shape* of the depth map only: the global scale stays free, so the
photometric loss and the pose net still agree on it as in plain Monodepth2 training.
"""
from __future__ import annotations

import torch


def scale_invariant_log_error(pred: torch.Tensor, gt: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """pred, gt (B, 1, H, W) positive depths -> scalar: mean over images of std_pixels(log pred - log gt).
    An image whose gt is all zero (a real clip among synthetic ones: no depth) is left out; none left -> 0."""
    has = gt.flatten(1).amax(dim=1) > 0
    d = torch.log(pred.float().clamp(min=eps)) - torch.log(gt.float().clamp(min=eps))  # fp32 under autocast too
    d = d.flatten(1)[has]
    if len(d) == 0:
        return pred.sum() * 0.0
    return torch.sqrt(d.var(dim=1, unbiased=False) + 1e-8).mean()


def depth_supervision_loss(outputs: dict, gt: torch.Tensor, scales: tuple[int, ...]) -> torch.Tensor:
    """Average of the scale-invariant error over the model's scales (each already upsampled to full size)."""
    terms = [scale_invariant_log_error(outputs[("depth", s)], gt) for s in scales if ("depth", s) in outputs]
    return torch.stack(terms).mean()

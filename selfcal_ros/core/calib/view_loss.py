"""Monodepth2's view-synthesis loss for one triplet at one scale: min-reprojection over the two sources, with
auto-masking against the unwarped sources (the photometric estimator, the triplet bundle's score and the learned
path all use it)."""
from __future__ import annotations

import torch

from selfcal_ros.core.cameras.models import CameraModel
from selfcal_ros.core.geometry import pixel_grid, warp
from selfcal_ros.core.losses import min_reprojection, photometric


def identity_loss(frames: torch.Tensor) -> torch.Tensor:
    """frames (B, 3, 3, h, w) -> (B, 2, h, w) photometric error of the unwarped sources (auto-masking)."""
    return torch.cat([photometric(frames[:, 0], frames[:, 1]), photometric(frames[:, 2], frames[:, 1])], 1)


def photometric_loss(frames: torch.Tensor, depth: torch.Tensor, T_prev: torch.Tensor, T_next: torch.Tensor,
                     model: CameraModel, params: torch.Tensor, identity: torch.Tensor | None = None,
                     reduce: bool = True, lens: torch.Tensor | None = None) -> torch.Tensor:
    """Monodepth2's min-reprojection loss with auto-masking at one scale.

    frames (B, 3, 3, h, w) [prev, cur, next], depth (B, 1, h, w) of cur as `model` pairs it (z-depth for a
    pinhole, the range along the ray for a fisheye), T_prev / T_next (B, 4, 4) = T_src_cur, params (B, P) of
    `model`, identity (B, 2, h, w) from `identity_loss` (cached by the caller; computed when None) -> scalar
    (reduce) or (B,) per-triplet loss. Only target pixels inside the model's image domain count, and with `lens`
    (1, 1, h, w) bool (a fisheye's image circle) only those inside it, sampling inside the source's circle."""
    tgt = frames[:, 1]
    ident = identity if identity is not None else identity_loss(frames)
    ident = [ident[:, 0:1], ident[:, 1:2]]
    b, _, h, w = tgt.shape
    pix = pixel_grid(h, w, params.dtype, params.device).expand(b, 2, h * w)
    inside = model.unproject_valid(pix, params.detach()).reshape(b, 1, h, w)
    inside = inside & lens if lens is not None else inside
    rep, valid = [], []
    for src, T in ((frames[:, 0], T_prev), (frames[:, 2], T_next)):
        warped, ok = warp(src, depth, T, model, params, src_valid=lens)
        rep.append(photometric(warped, tgt))
        valid.append(ok & inside)
    # noise=0: no global RNG draw, so rounds are deterministic and an A/B compares like with like.
    loss, _, weight = min_reprojection(rep, ident, valid, noise=0.0)
    weight = weight * inside.to(weight.dtype)   # outside the image domain or circle never votes
    per = (loss * weight).sum((1, 2, 3)) / weight.sum((1, 2, 3)).clamp(min=1.0)
    return per.mean() if reduce else per

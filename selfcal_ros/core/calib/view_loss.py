"""Monodepth2's view-synthesis loss for one triplet at one scale: min-reprojection over the two sources, with
auto-masking against the unwarped sources (the photometric estimator, the triplet bundle's score and the learned
path all use it)."""
from __future__ import annotations

import torch

from selfcal_ros.core.camera import CameraModel
from selfcal_ros.core.geometry import pixel_grid, warp, warp_model
from selfcal_ros.core.losses import min_reprojection, photometric


def identity_loss(frames: torch.Tensor) -> torch.Tensor:
    """frames (B, 3, 3, h, w) -> (B, 2, h, w) photometric error of the unwarped sources (auto-masking)."""
    return torch.cat([photometric(frames[:, 0], frames[:, 1]), photometric(frames[:, 2], frames[:, 1])], 1)


def photometric_loss(frames: torch.Tensor, depth: torch.Tensor, T_prev: torch.Tensor, T_next: torch.Tensor,
                     K: torch.Tensor, identity: torch.Tensor | None = None, reduce: bool = True,
                     model: CameraModel | None = None, lens: torch.Tensor | None = None) -> torch.Tensor:
    """Monodepth2's min-reprojection loss with auto-masking at one scale.

    frames (B, 3, 3, h, w) [prev, cur, next], depth (B, 1, h, w) of cur, T_prev / T_next (B, 4, 4) = T_src_cur,
    K (B, 3, 3), identity (B, 2, h, w) from `identity_loss` (cached by the caller; computed when None)
    -> scalar (reduce) or (B,) per-triplet loss.
    With `model` (a fisheye CameraModel) K is that model's parameters (B, P), depth is the range along the ray,
    and lens (1, 1, h, w) bool is the image circle: samples must land inside the source's circle, and only
    target pixels inside it (and inside the model's image domain) count."""
    tgt = frames[:, 1]
    ident = identity if identity is not None else identity_loss(frames)
    ident = [ident[:, 0:1], ident[:, 1:2]]
    inside = None
    if model is not None:
        b, _, h, w = tgt.shape
        pix = pixel_grid(h, w, K.dtype, K.device).expand(b, 2, h * w)
        inside = model.unproject_valid(pix, K.detach()).reshape(b, 1, h, w)
        inside = inside & lens if lens is not None else inside
    rep, valid = [], []
    for src, T in ((frames[:, 0], T_prev), (frames[:, 2], T_next)):
        if model is None:
            warped, ok = warp(src, depth, T, K)
        else:
            warped, ok = warp_model(src, depth, T, model, K, src_valid=lens)
            ok = ok & inside
        rep.append(photometric(warped, tgt))
        valid.append(ok)
    # noise=0: no global RNG draw, so rounds are deterministic and an A/B compares like with like.
    loss, _, weight = min_reprojection(rep, ident, valid, noise=0.0)
    if inside is not None:
        weight = weight * inside.to(weight.dtype)   # the black outside the image circle never votes
    per = (loss * weight).sum((1, 2, 3)) / weight.sum((1, 2, 3)).clamp(min=1.0)
    return per.mean() if reduce else per

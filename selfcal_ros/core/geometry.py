"""Batched, differentiable multi-view geometry: backprojection, rigid transforms, projection, view synthesis.

All functions are differentiable w.r.t. depth, pose and K. Pixel (u, v) has its centre at integer coordinates;
grid_sample with align_corners=False wants pixel centres at 2 * (u + 0.5) / W - 1.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

if TYPE_CHECKING:   # cameras/models.py's PinholeModel folds its warp with intrinsics_inverse (below)
    from selfcal_ros.core.cameras.models import CameraModel


def pixel_grid(height: int, width: int, dtype: torch.dtype = torch.float32,
               device: torch.device | str | None = None) -> torch.Tensor:
    """(2, H*W) pixel-centre coordinates (u, v), row-major."""
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype, device=device),
                          torch.arange(width, dtype=dtype, device=device), indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1)])


def homogeneous_grid(height: int, width: int, dtype: torch.dtype = torch.float32,
                     device: torch.device | str | None = None) -> torch.Tensor:
    """(3, H*W) homogeneous pixel-centre coordinates (u, v, 1)."""
    g = pixel_grid(height, width, dtype, device)
    return torch.cat([g, torch.ones_like(g[:1])])


def intrinsics_inverse(K: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) -> (B, 3, 3) inverse; closed form for upper-triangular K (exact gradients, float64 safe)."""
    fx, fy, cx, cy, s = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 0, 1]
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    rows = [torch.stack([1 / fx, -s / (fx * fy), (s * cy - cx * fy) / (fx * fy)], -1),
            torch.stack([zero, 1 / fy, -cy / fy], -1),
            torch.stack([zero, zero, one], -1)]
    return torch.stack(rows, -2)


def backproject(depth: torch.Tensor, K_inv: torch.Tensor) -> torch.Tensor:
    """depth (B, 1, H, W) z-depth, K_inv (B, 3, 3) -> points (B, 3, H*W) in the camera frame."""
    b, _, h, w = depth.shape
    rays = K_inv @ homogeneous_grid(h, w, depth.dtype, depth.device)  # (B, 3, H*W), z = 1
    return rays * depth.reshape(b, 1, h * w)


def transform(T: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """T (B, 4, 4) rigid transform, X (B, 3, N) -> (B, 3, N)."""
    return T[:, :3, :3] @ X + T[:, :3, 3:]


def project(X: torch.Tensor, K: torch.Tensor, image_size: tuple[int, int] | None = None,
            eps: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """X (B, 3, N), K (B, 3, 3) -> pix (B, 2, N), valid (B, 1, N) bool.

    valid: z > eps, and inside the image [-0.5, W - 0.5] x [-0.5, H - 0.5] when image_size = (H, W) is given.
    """
    p = K @ X
    z = p[:, 2:3]
    valid = X[:, 2:3] > eps
    pix = p[:, :2] / z.clamp(min=eps)
    if image_size is not None:
        h, w = image_size
        u, v = pix[:, 0:1], pix[:, 1:2]
        valid = valid & (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
    return pix, valid


def pixels_to_grid(pix: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """pix (B, 2, H*W) -> grid (B, H, W, 2) for F.grid_sample(align_corners=False)."""
    b = pix.shape[0]
    scale = pix.new_tensor([2.0 / width, 2.0 / height]).view(1, 2, 1)
    grid = (pix + 0.5) * scale - 1.0
    return grid.permute(0, 2, 1).reshape(b, height, width, 2)


def skew(v: torch.Tensor) -> torch.Tensor:
    """(B, 3) -> (B, 3, 3) cross-product matrix."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], -1).reshape(*v.shape[:-1], 3, 3)


def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    """(B, 3) axis-angle (angle = norm, radians) -> (B, 3, 3) rotation (Rodrigues; Taylor series near 0)."""
    theta2 = (aa * aa).sum(-1, keepdim=True)[..., None]  # (B, 1, 1)
    small = theta2 < 1e-8
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = theta2_safe.sqrt()
    # sin(t)/t and (1 - cos(t))/t^2 with their series so gradients stay finite at t = 0.
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2_safe)
    k = skew(aa)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand_as(k)
    return eye + a * k + b * (k @ k)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) rotation -> (B, 3) axis-angle; exact for angles in [0, pi) (near pi via the symmetric part)."""
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    theta = torch.acos(cos)
    w = torch.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1)  # 2 sin(t) axis
    sin = torch.sin(theta)
    small = theta < 1e-4
    factor = torch.where(small, 0.5 + theta ** 2 / 12, theta / (2 * sin.clamp(min=1e-12)))
    out = w * factor[:, None]
    # Near pi, sin -> 0 and w loses the axis: take it from the largest column of
    # a a^T = (sym(R) - cos I) / (1 - cos).
    near_pi = theta > 3.0
    if bool(near_pi.any()):
        eye = torch.eye(3, dtype=R.dtype, device=R.device)
        S = ((R + R.transpose(-1, -2)) / 2 - cos[:, None, None] * eye) / (1 - cos[:, None, None]).clamp(min=1e-12)
        diag = S.diagonal(dim1=-2, dim2=-1)
        idx = diag.argmax(-1)
        col = S[torch.arange(R.shape[0]), :, idx]
        axis = col / col.norm(dim=-1, keepdim=True).clamp(min=1e-12)
        axis = torch.where((axis * w).sum(-1, keepdim=True) < 0, -axis, axis)  # sign from the skew part
        out = torch.where(near_pi[:, None], axis * theta[:, None], out)
    return out


def pose_from_axisangle_translation(aa: torch.Tensor, t: torch.Tensor, invert: bool = False) -> torch.Tensor:
    """aa (B, 3), t (B, 3) -> T (B, 4, 4) = [R | t]; invert=True returns its inverse [R^T | -R^T t]."""
    R = axis_angle_to_matrix(aa)
    t = t[..., None]
    if invert:
        R = R.transpose(-1, -2)
        t = -R @ t
    bottom = torch.zeros_like(R[:, :1, :])
    bottom = torch.cat([bottom, torch.ones_like(bottom[:, :, :1])], -1)
    return torch.cat([torch.cat([R, t], -1), bottom], -2)


def sample(src: torch.Tensor, pix: torch.Tensor, padding_mode: str = "border") -> torch.Tensor:
    """Bilinearly sample src (B, C, H, W) at pix (B, 2, H*W) in pixel coordinates -> (B, C, H, W)."""
    _, _, h, w = src.shape
    # A non-finite coordinate (NaN depth or pose) crashes grid_sample's backward: send it outside the image.
    grid = torch.nan_to_num(pixels_to_grid(pix, h, w).to(src.dtype), nan=-2.0, posinf=-2.0, neginf=-2.0)
    return F.grid_sample(src, grid, mode="bilinear", padding_mode=padding_mode, align_corners=False)


def warp(src: torch.Tensor, depth_tgt: torch.Tensor, T_src_tgt: torch.Tensor, model: CameraModel,
         params: torch.Tensor, padding_mode: str = "border",
         src_valid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Synthesise the target view from a source view, for any CameraModel.

    src (B, C, H, W) source image, depth_tgt (B, 1, H, W) what the model's rays pair with (model.depth_kind:
    z-depth, or range for fisheye models), T_src_tgt (B, 4, 4), params (B, P) in the model's order
    -> warped (B, C, H, W), valid (B, 1, H, W) bool (projectable into the source and inside its image).
    src_valid (B or 1, 1, H, W) bool: the source's usable pixels (a fisheye's image circle); samples that touch
    anything outside it are invalid."""
    b, _, h, w = src.shape
    pix = pixel_grid(h, w, depth_tgt.dtype, depth_tgt.device)
    pix_src, valid = model.transfer(pix, depth_tgt.reshape(b, 1, h * w), T_src_tgt, params)
    valid = (valid & model.in_image(pix_src, w, h)).reshape(b, 1, h, w)     # False for NaN too
    if src_valid is not None:
        # Bilinear taps must all lie inside: > 0.999 of the sampled mask (zeros outside the image).
        inside = sample(src_valid.to(src.dtype).expand(b, 1, h, w), pix_src.detach(), "zeros") > 0.999
        valid = valid & inside
    return sample(src, pix_src, padding_mode), valid


def pinhole_params(K: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) -> (B, 4) (fx, fy, cx, cy) for PinholeModel."""
    return torch.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]], -1)


def disp_to_depth(disp: torch.Tensor, min_depth: float, max_depth: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Sigmoid disparity (B, 1, H, W) in [0, 1] -> (scaled disparity, depth), depth in [min_depth, max_depth]."""
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    scaled = min_disp + (max_disp - min_disp) * disp
    return scaled, 1.0 / scaled


__all__ = ["pixel_grid", "homogeneous_grid", "intrinsics_inverse", "backproject", "transform", "project",
           "pixels_to_grid", "skew", "axis_angle_to_matrix", "matrix_to_axis_angle",
           "pose_from_axisangle_translation", "sample", "warp", "pinhole_params", "disp_to_depth"]

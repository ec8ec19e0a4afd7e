"""Camera models, the torch side of every Camera: projection of camera-frame points to pixels and back, with a flat
parameter vector (B, P) in `param_names` order. The pinhole model is here; the fisheyes in cameras/fisheye_models.py.

Pixel convention (OpenCV/ROS): pixel (u, v) has its centre at integer coordinates, the image spans
[-0.5, W - 0.5] x [-0.5, H - 0.5]. Resizing by sx therefore maps u' + 0.5 = (u + 0.5) * sx, so
cx' = (cx + 0.5) * sx - 0.5 (not cx * sx); this matches cv2.resize / F.interpolate(align_corners=False).
"""
from __future__ import annotations

from abc import ABC, abstractmethod

import torch

from selfcal_ros.core.geometry import intrinsics_inverse
from selfcal_ros.errors import UserError

PARAM_NAMES = ("fx", "fy", "cx", "cy")   # the pinhole intrinsics, in this order everywhere


class CameraModel(ABC):
    """A camera model: projection of camera-frame points to pixels and back, with a flat parameter vector.

    Parameters are (B, P) tensors in the order of `param_names`; pinhole is (fx, fy, cx, cy). New models
    (UCM, EUCM, Double Sphere) subclass this and register in `CAMERA_MODELS`.
    """

    name: str = ""
    param_names: tuple[str, ...] = ()
    shape_names: tuple[str, ...] = ()     # parameters after fx, fy, cx, cy (a fisheye's lens shape)
    shape_domain: dict[str, tuple[float, float]] = {}   # open interval where each shape parameter is defined
    # What unproject's rays pair with: "z" (rays with z = 1, times z-depth) or "range" (unit rays, times the
    # distance from the optical centre; fisheye models, which see beyond 90 degrees where z <= 0).
    depth_kind: str = "z"

    @abstractmethod
    def project(self, points: torch.Tensor, params: torch.Tensor, eps: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
        """points (B, 3, N) in the camera frame, params (B, P) -> pix (B, 2, N), valid (B, 1, N) bool."""

    @abstractmethod
    def unproject(self, pix: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        """pix (B, 2, N) -> rays (B, 3, N) scaled so that z = 1 (multiply by z-depth to get points)."""

    def unproject_valid(self, pix: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        """pix (B, 2, N) -> (B, 1, N) bool: inside the model's image domain (where unproject is defined; a
        pinhole's is the whole plane)."""
        return torch.ones_like(pix[:, :1], dtype=torch.bool)

    def transfer(self, pix: torch.Tensor, depth: torch.Tensor, T_src_tgt: torch.Tensor, params: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """Where target pixels land in a source view: pix (2, N) or (B, 2, N), depth (B, 1, N) as the model pairs it,
        T_src_tgt (B, 4, 4) -> (source pixels (B, 2, N), valid (B, 1, N): projectable). Unproject, move, project;
        a model may fold the chain (PinholeModel)."""
        X = self.unproject(pix.expand(len(params), *pix.shape[-2:]), params) * depth
        return self.project(T_src_tgt[:, :3, :3] @ X + T_src_tgt[:, :3, 3:], params)

    @abstractmethod
    def scale_params(self, params: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
        """params (B, P) for an image resized by (sx, sy) (pixel-centre convention) -> (B, P)."""

    @abstractmethod
    def param_bounds(self, width: int, height: int) -> dict[str, tuple[float, float]]:
        """name -> (scale, offset) of the sigmoid parameterisation value = sigmoid(p) * scale + offset."""

    def in_image(self, pix: torch.Tensor, width: int, height: int) -> torch.Tensor:
        """pix (B, 2, N) -> (B, 1, N) bool: inside the image extent [-0.5, W - 0.5] x [-0.5, H - 0.5]."""
        u, v = pix[:, 0:1], pix[:, 1:2]
        return (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)


class PinholeModel(CameraModel):
    """Pinhole without distortion: u = fx x / z + cx, v = fy y / z + cy."""

    name = "pinhole"
    param_names = PARAM_NAMES

    def project(self, points: torch.Tensor, params: torch.Tensor, eps: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
        z = points[:, 2:3]
        valid = z > eps
        # Clamp only the divisor so points behind the camera stay finite (they are masked out by `valid`).
        xy = points[:, :2] / z.clamp(min=eps)
        f = params[:, 0:2, None]
        c = params[:, 2:4, None]
        return xy * f + c, valid

    def unproject(self, pix: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        f = params[:, 0:2, None]
        c = params[:, 2:4, None]
        xy = (pix - c) / f
        return torch.cat([xy, torch.ones_like(xy[:, :1])], dim=1)

    def transfer(self, pix: torch.Tensor, depth: torch.Tensor, T_src_tgt: torch.Tensor, params: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        # K R K^-1 and K t fold the whole chain into one 3x3 product per pixel (cheaper than unproject + project).
        K = pinhole_K(params)
        KR = K @ T_src_tgt[:, :3, :3] @ intrinsics_inverse(K)
        Kt = K @ T_src_tgt[:, :3, 3:]
        p = (KR @ torch.cat([pix, torch.ones_like(pix[..., :1, :])], -2)) * depth + Kt
        z = p[:, 2:3]
        return p[:, :2] / z.clamp(min=1e-3), z > 1e-3

    def scale_params(self, params: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
        s = params.new_tensor([sx, sy, sx, sy])
        shift = params.new_tensor([0.0, 0.0, 0.5 * sx - 0.5, 0.5 * sy - 0.5])
        return params * s + shift

    def param_bounds(self, width: int, height: int) -> dict[str, tuple[float, float]]:
        # vidar's bounds: focal lengths in (0, H + W), principal point inside the image.
        return {"fx": (float(width + height), 0.0), "fy": (float(width + height), 0.0),
                "cx": (float(width), 0.0), "cy": (float(height), 0.0)}


def pinhole_K(params: torch.Tensor) -> torch.Tensor:
    """(B, >= 4) (fx, fy, cx, cy, ...) -> (B, 3, 3) camera matrices (differentiable)."""
    fx, fy, cx, cy = params[:, 0], params[:, 1], params[:, 2], params[:, 3]
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    return torch.stack([fx, zero, cx, zero, fy, cy, zero, zero, one], -1).view(-1, 3, 3)


CAMERA_MODELS: dict[str, type[CameraModel]] = {"pinhole": PinholeModel}


def get_camera_model(name: str) -> CameraModel:
    """The camera model registered as `name` (UserError for an unknown one)."""
    # Registers ucm, eucm, ds; imported late because it imports this module.
    import selfcal_ros.core.cameras.fisheye_models  # noqa: F401

    if name not in CAMERA_MODELS:
        raise UserError(f"unknown camera model {name!r} (known: {', '.join(sorted(CAMERA_MODELS))})")
    return CAMERA_MODELS[name]()

"""Fisheye camera models: Unified (UCM), Extended Unified (EUCM), Double Sphere (DS) and Kannala-Brandt equidistant.

Formulas from Usenko, Demmel, Cremers, "The Double Sphere Camera Model" (3DV 2018), which restates UCM (Geyer &
Daniilidis / Mei, in its (fx, fy, cx, cy, alpha) form), EUCM (Khomutenko et al. 2016) and Kannala-Brandt (2006,
OpenCV's `fisheye` / ROS `equidistant`) in one notation. Points (B, 3, N) in the camera frame (x right, y down,
z forward), pixels (B, 2, N) with pixel centres at integer coordinates, params (B, P) in `param_names` order.

Depth convention: a fisheye sees beyond 90 degrees from its axis, where z-depth is zero or negative, so these
models' `unproject` returns UNIT rays and the depth that goes with them is the range (Euclidean distance from the
optical centre, metres): X = unproject(pix) * range. `depth_kind = "range"` marks this (pinhole: "z").
"""
from __future__ import annotations

import torch

from selfcal_ros.core.cameras.models import CAMERA_MODELS, CameraModel, PARAM_NAMES

_EPS = 1e-9
# Square roots in unproject clamp at _EPS, not 0: sqrt'(0) is infinite, and on the image-domain boundary (or at a
# masked pixel outside it) inf x 0 made NaN gradients for the whole camera (measured: one round in 23 rolled back).


def _split(params: torch.Tensor, n: int) -> list[torch.Tensor]:
    """params (B, P) -> n tensors (B, 1, 1), broadcastable against (B, 1, N)."""
    return [params[:, i, None, None] for i in range(n)]


def _alpha_w(alpha: torch.Tensor) -> torch.Tensor:
    """UCM/EUCM/DS validity slope w: points are projectable iff z > -w d (Usenko et al. eq. for Omega)."""
    a = alpha.clamp(_EPS, 1 - _EPS)
    return torch.where(a <= 0.5, a / (1 - a), (1 - a) / a)


class FisheyeModel(CameraModel):
    """Shared parts: (fx, fy, cx, cy) first, shape parameters after; unit rays; range depth."""

    depth_kind = "range"

    def _normalised(self, pix: torch.Tensor, params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """pix (B, 2, N) -> (mx, my) each (B, 1, N): (u - cx) / fx, (v - cy) / fy."""
        fx, fy, cx, cy = _split(params, 4)
        return (pix[:, 0:1] - cx) / fx, (pix[:, 1:2] - cy) / fy

    def _to_pixels(self, x: torch.Tensor, y: torch.Tensor, den: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        fx, fy, cx, cy = _split(params, 4)
        # Clamp only the divisor so unprojectable points stay finite (their `valid` is False).
        den = den.clamp(min=1e-6)
        return torch.cat([fx * x / den + cx, fy * y / den + cy], dim=1)

    def unproject_valid(self, pix: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        """(B, 2, N) -> (B, 1, N) bool: pixels inside the model's image domain Theta (where unproject is defined)."""
        raise NotImplementedError

    def scale_params(self, params: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
        # Focal lengths and principal point scale like the pinhole's (pixel-centre convention); the shape
        # parameters act on normalised coordinates and do not change with resolution.
        n = params.shape[1]
        s = params.new_tensor([sx, sy, sx, sy] + [1.0] * (n - 4))
        shift = params.new_tensor([0.0, 0.0, 0.5 * sx - 0.5, 0.5 * sy - 0.5] + [0.0] * (n - 4))
        return params * s + shift

    def _focal_bounds(self, width: int, height: int) -> dict[str, tuple[float, float]]:
        return {"fx": (float(width + height), 0.0), "fy": (float(width + height), 0.0),
                "cx": (float(width), 0.0), "cy": (float(height), 0.0)}


class UCMModel(FisheyeModel):
    """Unified camera model: pi(x) = (fx x / (alpha d + (1 - alpha) z) + cx, fy y / (...) + cy), d = |x|.

    Equivalent to Mei's sphere model with xi = alpha / (1 - alpha) and focal length gamma = f / (1 - alpha)."""

    name = "ucm"
    param_names = (*PARAM_NAMES, "alpha")
    shape_names = ("alpha",)
    shape_domain = {"alpha": (0.0, 1.0)}

    def project(self, points: torch.Tensor, params: torch.Tensor, eps: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
        (alpha,) = _split(params[:, 4:], 1)
        x, y, z = points[:, 0:1], points[:, 1:2], points[:, 2:3]
        d = (x * x + y * y + z * z).clamp(min=_EPS).sqrt()
        den = alpha * d + (1 - alpha) * z
        valid = (z > -_alpha_w(alpha) * d) & (den > eps * d) & (d > eps)
        return self._to_pixels(x, y, den, params), valid

    def unproject(self, pix: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        (alpha,) = _split(params[:, 4:], 1)
        mx, my = self._normalised(pix, params)
        mx, my = mx * (1 - alpha), my * (1 - alpha)
        r2 = mx * mx + my * my
        xi = alpha / (1 - alpha)
        # Lift onto the unit sphere (Mei): the larger root of the sphere-line intersection.
        k = (xi + (1 + (1 - xi * xi) * r2).clamp(min=_EPS).sqrt()) / (1 + r2)
        return torch.cat([k * mx, k * my, k - xi], dim=1)

    def unproject_valid(self, pix: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        (alpha,) = _split(params[:, 4:], 1)
        mx, my = self._normalised(pix, params)
        r2 = (mx * mx + my * my) * (1 - alpha) ** 2
        bound = (1 - alpha) ** 2 / (2 * alpha - 1).clamp(min=_EPS)
        return (alpha <= 0.5) | (r2 <= bound)

    def param_bounds(self, width: int, height: int) -> dict[str, tuple[float, float]]:
        # alpha in (0, 0.8): vidar reports NaNs for alpha >= 0.8 (the valid image disc shrinks fast there).
        return {**self._focal_bounds(width, height), "alpha": (0.8, 0.0)}


class EUCMModel(FisheyeModel):
    """Extended UCM (Khomutenko et al. 2016): UCM with d = sqrt(beta (x^2 + y^2) + z^2), beta > 0."""

    name = "eucm"
    param_names = (*PARAM_NAMES, "alpha", "beta")
    shape_names = ("alpha", "beta")
    shape_domain = {"alpha": (0.0, 1.0), "beta": (0.0, float("inf"))}

    def project(self, points: torch.Tensor, params: torch.Tensor, eps: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
        alpha, beta = _split(params[:, 4:], 2)
        x, y, z = points[:, 0:1], points[:, 1:2], points[:, 2:3]
        d = (beta * (x * x + y * y) + z * z).clamp(min=_EPS).sqrt()
        den = alpha * d + (1 - alpha) * z
        n = (x * x + y * y + z * z).sqrt()
        valid = (z > -_alpha_w(alpha) * d) & (den > eps * d) & (n > eps)
        return self._to_pixels(x, y, den, params), valid

    def unproject(self, pix: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        alpha, beta = _split(params[:, 4:], 2)
        mx, my = self._normalised(pix, params)
        r2 = mx * mx + my * my
        root = (1 - (2 * alpha - 1) * beta * r2).clamp(min=_EPS).sqrt()
        mz = (1 - beta * alpha * alpha * r2) / (alpha * root + (1 - alpha))
        ray = torch.cat([mx, my, mz], dim=1)
        return ray / ray.norm(dim=1, keepdim=True).clamp(min=_EPS)

    def unproject_valid(self, pix: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        alpha, beta = _split(params[:, 4:], 2)
        mx, my = self._normalised(pix, params)
        r2 = mx * mx + my * my
        return (alpha <= 0.5) | (r2 <= 1 / (beta * (2 * alpha - 1)).clamp(min=_EPS))

    def param_bounds(self, width: int, height: int) -> dict[str, tuple[float, float]]:
        # alpha in (0, 1) and beta in (0.01, 4.01): beta > 0 keeps d real; beta ~ 1 for most lenses.
        return {**self._focal_bounds(width, height), "alpha": (1.0, 0.0), "beta": (4.0, 0.01)}


class DoubleSphereModel(FisheyeModel):
    """Double Sphere (Usenko et al. 2018): two unit spheres offset by xi, then a UCM-like alpha projection.

    d1 = |x|, d2 = |(x, y, xi d1 + z)|, pi = (fx x / (alpha d2 + (1 - alpha)(xi d1 + z)) + cx, ...)."""

    name = "ds"
    param_names = ("fx", "fy", "cx", "cy", "xi", "alpha")
    shape_names = ("xi", "alpha")
    shape_domain = {"xi": (-1.0, 1.0), "alpha": (0.0, 1.0)}

    def project(self, points: torch.Tensor, params: torch.Tensor, eps: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
        xi, alpha = _split(params[:, 4:], 2)
        x, y, z = points[:, 0:1], points[:, 1:2], points[:, 2:3]
        d1 = (x * x + y * y + z * z).clamp(min=_EPS).sqrt()
        zs = xi * d1 + z
        d2 = (x * x + y * y + zs * zs).clamp(min=_EPS).sqrt()
        den = alpha * d2 + (1 - alpha) * zs
        w1 = _alpha_w(alpha)
        w2 = (w1 + xi) / (2 * w1 * xi + xi * xi + 1).clamp(min=_EPS).sqrt()
        valid = (z > -w2 * d1) & (den > eps * d1) & (d1 > eps)
        return self._to_pixels(x, y, den, params), valid

    def unproject(self, pix: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        xi, alpha = _split(params[:, 4:], 2)
        mx, my = self._normalised(pix, params)
        r2 = mx * mx + my * my
        mz = (1 - alpha * alpha * r2) / (alpha * (1 - (2 * alpha - 1) * r2).clamp(min=_EPS).sqrt() + 1 - alpha)
        # Back from the second sphere to the first: scale onto it, then shift by xi along z (a unit ray).
        k = (mz * xi + (mz * mz + (1 - xi * xi) * r2).clamp(min=_EPS).sqrt()) / (mz * mz + r2)
        return torch.cat([k * mx, k * my, k * mz - xi], dim=1)

    def unproject_valid(self, pix: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        _, alpha = _split(params[:, 4:], 2)
        mx, my = self._normalised(pix, params)
        r2 = mx * mx + my * my
        return (alpha <= 0.5) | (r2 <= 1 / (2 * alpha - 1).clamp(min=_EPS))

    def param_bounds(self, width: int, height: int) -> dict[str, tuple[float, float]]:
        # xi in (-1, 1), alpha in (0, 1): the ranges where the model is defined and invertible.
        return {**self._focal_bounds(width, height), "xi": (2.0, -1.0), "alpha": (1.0, 0.0)}


class KannalaBrandtModel(FisheyeModel):
    """Equidistant / Kannala-Brandt (OpenCV fisheye, ROS `equidistant`): theta = atan2(r, z),
    theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8), u = fx theta_d x / r + cx.

    Not learnable (no param_bounds): the published form that learned models are fitted to and read from."""

    name = "equidistant"
    param_names = ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")
    shape_names = ("k1", "k2", "k3", "k4")

    @staticmethod
    def _poly(theta: torch.Tensor, k: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """theta_d(theta) and its derivative d theta_d / d theta."""
        t2 = theta * theta
        p = 1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))
        dp = 1 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))
        return theta * p, dp

    def project(self, points: torch.Tensor, params: torch.Tensor, eps: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
        k = _split(params[:, 4:], 4)
        x, y, z = points[:, 0:1], points[:, 1:2], points[:, 2:3]
        r = (x * x + y * y).clamp(min=_EPS * _EPS).sqrt()
        theta = torch.atan2(r, z)
        theta_d, slope = self._poly(theta, k)
        # theta_d / r -> 1 / z on the axis; r is clamped above so this stays finite and differentiable.
        s = theta_d / r
        n = (x * x + y * y + z * z).sqrt()
        valid = (slope > 0) & (n > eps)
        return self._to_pixels(x * s, y * s, torch.ones_like(s), params), valid

    def unproject(self, pix: torch.Tensor, params: torch.Tensor, iters: int = 12) -> torch.Tensor:
        k = _split(params[:, 4:], 4)
        mx, my = self._normalised(pix, params)
        theta_d = (mx * mx + my * my).clamp(min=_EPS * _EPS).sqrt()
        theta = theta_d.clone()
        for _ in range(iters):      # Newton on theta_d(theta) = theta_d (monotonic inside the valid region)
            f, df = self._poly(theta, k)
            theta = (theta - (f - theta_d) / df.clamp(min=1e-6)).clamp(0.0, 3.14159)
        s = torch.sin(theta) / theta_d
        return torch.cat([mx * s, my * s, torch.cos(theta)], dim=1)

    def unproject_valid(self, pix: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        k = _split(params[:, 4:], 4)
        mx, my = self._normalised(pix, params)
        theta_d = (mx * mx + my * my).sqrt()
        theta = self.unproject(pix, params)[:, 2:3].clamp(-1, 1).acos()
        f, df = self._poly(theta, k)
        return (df > 0) & ((f - theta_d).abs() < 1e-6 * (1 + theta_d))

    def param_bounds(self, width: int, height: int) -> dict[str, tuple[float, float]]:
        raise NotImplementedError("the equidistant model is a fitting target, not learnable")


FISHEYE_MODELS: dict[str, type[FisheyeModel]] = {"ucm": UCMModel, "eucm": EUCMModel, "ds": DoubleSphereModel}
# Learnable fisheye models join the registry IntrinsicNet / ModelConfig read; the equidistant one does not.
CAMERA_MODELS.update(FISHEYE_MODELS)


def ray_angle(rays: torch.Tensor) -> torch.Tensor:
    """(B, 3, N) rays -> (B, 1, N) angle from the optical axis, radians."""
    r = rays[:, :2].norm(dim=1, keepdim=True)
    return torch.atan2(r, rays[:, 2:3])


__all__ = ["FisheyeModel", "UCMModel", "EUCMModel", "DoubleSphereModel", "KannalaBrandtModel", "FISHEYE_MODELS",
           "ray_angle"]

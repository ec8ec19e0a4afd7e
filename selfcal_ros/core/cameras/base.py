"""`Camera`: the one interface every camera of the project has, whatever its model.

A Camera is the intrinsics of one image size: named parameters (fx, fy, cx, cy first, then a model's shape or a
lens' k1, k2), their torch `CameraModel` (project / unproject for batches, cameras/models.py and
cameras/fisheye_models.py), and what callers need without knowing the model: numpy and torch projection of points,
the rays of pixels as the model's depth pairs with them (z-depth for a pinhole, range along the ray for a fisheye),
the normalised image plane that PnP and the essential matrix work on, the projection's Jacobian in the parameters,
rescaling, the lens it carries, and the CameraInfo / calibration-file conversion. Subclasses: PinholeCamera
(cameras/pinhole.py; DistortedPinhole, cameras/distorted.py, adds a lens) and FisheyeCamera (cameras/fisheye.py:
ucm, eucm, ds). The registry by name: cameras/registry.py.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:
    from pathlib import Path

    from selfcal_ros.core.cameras.distorted import LensDistortion
    from selfcal_ros.core.cameras.models import CameraModel

# The normalised plane (z = 1) is used only within this angle of the optical axis: beyond it the plane stretches a
# pixel of error into a large one (tan 80 deg = 5.7), and rays beyond 90 deg have no z = 1 point.
MAX_PLANE_ANGLE_DEG = 60.0


class Camera(ABC):
    """Intrinsics at (width, height); pixel centres at integer coordinates (cameras/models.py's convention)."""

    width: int
    height: int
    fov_deg: float | None = None      # a fisheye's field of view (full angle, degrees); None for a pinhole
    fit_rms_px: float | None = None   # RMS px of the fit that made this camera from a wire format (a fisheye's)

    @property
    @abstractmethod
    def model_name(self) -> str:
        """The registry name: pinhole, ucm, eucm or ds."""

    @property
    @abstractmethod
    def camera_model(self) -> CameraModel:
        """The torch model that projects for this camera's parameters (`tensor()`)."""

    @abstractmethod
    def as_dict(self) -> dict[str, float]:
        """Every parameter by name (fx, fy, cx, cy first)."""

    @abstractmethod
    def with_values(self, values: dict[str, float]) -> Camera:
        """The same camera with the given parameters replaced (the others kept)."""

    @abstractmethod
    def scaled(self, width: int, height: int) -> Camera:
        """The same camera for the image resized to (width, height) (the pixel-centre rule)."""

    @abstractmethod
    def to_camera_info(self, frame_id: str = "", d: list[float] | None = None,
                       distortion_model: str = "plumb_bob") -> dict:
        """CameraInfo plain data (sensor_msgs field names). d, distortion_model: a pinhole's held lens; a camera
        that carries its own D (DistortedPinhole) or fits one (a fisheye's equidistant) ignores them."""

    @abstractmethod
    def camera_info_and_residual(self, frame_id: str = "", d: list[float] | None = None,
                                 distortion_model: str = "plumb_bob") -> tuple[dict, float | None]:
        """What the node publishes for this camera: (CameraInfo plain data, the RMS px of the wire format's fit to
        the model, or None where the wire format is exact). d, distortion_model: a pinhole's held lens; a camera
        that carries its own D (DistortedPinhole) or fits one (a fisheye's equidistant) ignores them."""

    @abstractmethod
    def save_yaml(self, path: str | Path, camera_name: str = "camera", d: list[float] | None = None,
                  distortion_model: str = "plumb_bob") -> float | None:
        """Write the calibration file (ROS camera_info YAML), atomically; d as in camera_info_and_residual.
        -> the RMS px of the wire format's fit, or None."""

    @property
    def lens(self) -> LensDistortion | None:
        """The pinhole lens distortion this camera carries as parameters (DistortedPinhole); None otherwise."""
        return None

    @property
    def param_names(self) -> tuple[str, ...]:
        return tuple(self.as_dict())

    def shape_distance_px(self, other: Camera) -> float:
        """Pixels the shape difference to `other` moves the image by (a fisheye's shape, a lens' k1 and k2): what
        the gate measures those parameters in. A plain pinhole has no shape: 0."""
        return 0.0

    @property
    def without_lens(self) -> Camera:
        """The camera without a pinhole's lens distortion (DistortedPinhole drops its D); itself otherwise."""
        return self

    @property
    def depth_kind(self) -> str:
        """What `unproject`'s rays pair with: "z" (z-depth, rays with z = 1) or "range" (unit rays)."""
        return self.camera_model.depth_kind

    def tensor(self, dtype: torch.dtype = torch.float64) -> torch.Tensor:
        """(1, P) the camera model's parameters, in its `param_names` order."""
        d = self.as_dict()
        return torch.tensor([[d[n] for n in self.camera_model.param_names]], dtype=dtype)

    # -- projection --------------------------------------------------------------------------------------------
    def project(self, points: np.ndarray | torch.Tensor) -> tuple[Any, Any]:
        """points (N, 3) in the camera frame (numpy or torch) -> (pixels (N, 2), valid (N,) bool), same kind."""
        torch_in = isinstance(points, torch.Tensor)
        X = (points if torch_in else torch.from_numpy(np.asarray(points, np.float64))).T[None]
        pix, ok = self.camera_model.project(X, self.tensor(X.dtype).to(X.device))
        pix, ok = pix[0].T, ok[0, 0]
        return (pix, ok) if torch_in else (pix.numpy(), ok.numpy())

    def unproject(self, pix: np.ndarray | torch.Tensor) -> tuple[Any, Any]:
        """pix (N, 2) (numpy or torch) -> (rays (N, 3), valid (N,) bool), same kind: rays with z = 1 for a
        z-depth model, unit rays for a range model (`depth_kind`); valid: inside the model's image domain."""
        if not isinstance(pix, torch.Tensor):
            return model_rays(self.camera_model, self.tensor(), pix)
        P = pix.T[None]
        prm = self.tensor(P.dtype).to(P.device)
        rays = self.camera_model.unproject(P, prm)[0].T
        ok = self.camera_model.unproject_valid(P, prm)[0, 0] & torch.isfinite(rays).all(1)
        if self.depth_kind == "range":
            rays = rays / rays.norm(dim=1, keepdim=True).clamp(min=1e-12)
        return rays, ok

    def lift(self, pix: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """pix (N, 2), depth (N,) as the model pairs it (`depth_kind`) -> (points (N, 3), valid (N,) bool)."""
        rays, ok = self.unproject(pix)
        depth = np.asarray(depth, np.float64)
        return rays * depth[:, None], ok & np.isfinite(depth) & (depth > 0)

    def normalised(self, pix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """pix (N, 2) -> (points on the z = 1 plane (N, 2), valid (N,) bool: unprojectable and within
        MAX_PLANE_ANGLE_DEG of the axis). What PnP and the essential matrix take, with K = identity."""
        rays, ok = self.unproject(pix)
        return plane_points(rays if self.depth_kind == "range" else rays / np.linalg.norm(rays, axis=1)[:, None],
                            ok)

    def jacobian(self, points: np.ndarray, step: float = 1e-6) -> np.ndarray:
        """points (N, 3) -> (N, 2, P) d pixel / d parameter (`param_names` order), by central differences
        (relative step); PinholeCamera overrides it analytically."""
        d = self.as_dict()
        out = np.zeros((len(points), 2, len(d)))
        for j, (name, v) in enumerate(d.items()):
            h = step * max(abs(v), 1.0)
            plus, _ = self.with_values({name: v + h}).project(points)
            minus, _ = self.with_values({name: v - h}).project(points)
            out[:, :, j] = (plus - minus) / (2 * h)
        return out


def model_rays(model: CameraModel, params: torch.Tensor | np.ndarray, pix: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """pix (N, 2) pixels, params (P,) or (1, P) of the CameraModel -> (rays (N, 3) float64 as the model's depth
    pairs with them: z = 1, or unit rays for a range model; ok (N,) bool: inside the model's image domain, finite)."""
    P = torch.from_numpy(np.asarray(pix, np.float64).T)[None]
    prm = torch.as_tensor(np.asarray(params, np.float64)).reshape(1, -1)
    rays = model.unproject(P, prm)[0].numpy().T
    ok = model.unproject_valid(P, prm)[0, 0].numpy() & np.isfinite(rays).all(1)
    if model.depth_kind == "range":
        norm = np.linalg.norm(rays, axis=1, keepdims=True)
        rays = rays / np.where(norm > 0, norm, 1.0)
    return rays, ok


def plane_points(unit_rays: np.ndarray, ok: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """unit rays (N, 3) -> (their z = 1 points (N, 2), ok (N,): within MAX_PLANE_ANGLE_DEG of the axis, and `ok`)."""
    central = unit_rays[:, 2] > math.cos(math.radians(MAX_PLANE_ANGLE_DEG))
    if ok is not None:
        central = central & ok
    z = np.where(central, unit_rays[:, 2], 1.0)
    return unit_rays[:, :2] / z[:, None], central

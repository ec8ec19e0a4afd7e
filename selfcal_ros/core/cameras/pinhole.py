"""PinholeCamera: pinhole intrinsics as plain data (K at any resolution, CameraInfo fields, calibration YAML).

A `Camera` (cameras/base.py) whose torch model is cameras/models.py's PinholeModel.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from selfcal_ros.core.cameras.base import Camera
from selfcal_ros.core.cameras.models import PARAM_NAMES, CameraModel, PinholeModel
from selfcal_ros.errors import UserError


def finite_value(name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise UserError(f"camera {name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise UserError(f"camera {name} must be finite, got {v}")
    return v


@dataclass(frozen=True)
class PinholeCamera(Camera):
    """Pinhole intrinsics at a given image size (pixels, centre-of-pixel at integer coordinates)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not float(v).is_integer() or int(v) <= 0:
                raise UserError(f"camera {name} must be a positive integer, got {v!r}")
            object.__setattr__(self, name, int(v))
        for name in PARAM_NAMES:
            object.__setattr__(self, name, finite_value(name, getattr(self, name)))
        if self.fx <= 0 or self.fy <= 0:
            raise UserError(f"camera focal lengths must be > 0, got fx={self.fx} fy={self.fy}")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def as_dict(self) -> dict[str, float]:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}

    @property
    def model_name(self) -> str:
        return "pinhole"

    @property
    def camera_model(self) -> CameraModel:
        return PinholeModel()

    def jacobian(self, points: np.ndarray, step: float = 0.0) -> np.ndarray:
        """points (N, 3) -> (N, 2, 4) d pixel / d (fx, fy, cx, cy), analytic: u = fx x / z + cx, v = fy y / z + cy."""
        X = np.asarray(points, np.float64)
        out = np.zeros((len(X), 2, 4))
        out[:, 0, 0] = X[:, 0] / X[:, 2]
        out[:, 1, 1] = X[:, 1] / X[:, 2]
        out[:, 0, 2] = out[:, 1, 3] = 1.0
        return out

    @property
    def pinhole(self) -> PinholeCamera:
        """The plain K (a subclass drops what it adds, e.g. a lens)."""
        return self

    def with_values(self, values: dict[str, float]) -> PinholeCamera:
        """The same camera with the given parameters replaced (the others kept)."""
        v = {**self.as_dict(), **values}
        return PinholeCamera(self.width, self.height, v["fx"], v["fy"], v["cx"], v["cy"])

    def scaled(self, width: int, height: int) -> PinholeCamera:
        """The same camera for the image resized to (width, height)."""
        sx, sy = width / self.width, height / self.height
        return PinholeCamera(width, height, self.fx * sx, self.fy * sy,
                             (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5)

    def cropped(self, x0: int, y0: int, width: int, height: int) -> PinholeCamera:
        """The same camera for the crop image[y0:y0 + height, x0:x0 + width]."""
        return PinholeCamera(width, height, self.fx, self.fy, self.cx - x0, self.cy - y0)

    @classmethod
    def from_K(cls, K: np.ndarray | torch.Tensor | list, width: int, height: int) -> PinholeCamera:
        """From a (3, 3) camera matrix (skew ignored)."""
        K = np.asarray(K.detach().cpu() if isinstance(K, torch.Tensor) else K, dtype=np.float64)
        if K.shape != (3, 3):
            raise UserError(f"camera matrix must be 3x3, got shape {K.shape}")
        return cls(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])

    @classmethod
    def from_camera_info(cls, fields: dict) -> PinholeCamera:
        """From CameraInfo plain data {"width", "height", "k", "p", ...}; P is used when K is all zero."""
        try:
            width, height = fields["width"], fields["height"]
            k = [float(x) for x in fields.get("k") or []]
        except (KeyError, TypeError, ValueError) as e:
            raise UserError(f"camera_info is missing or has invalid fields: {e}") from None
        if len(k) != 9 or not any(k):
            p = [float(x) for x in fields.get("p") or []]
            if len(p) != 12 or not any(p):
                raise UserError("camera_info has neither a valid K (9 values) nor a valid P (12 values)")
            k = [p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]]
        return cls.from_K(np.array(k).reshape(3, 3), width, height)

    def to_camera_info(self, frame_id: str = "", d: list[float] | None = None,
                       distortion_model: str = "plumb_bob") -> dict:
        """CameraInfo plain data (sensor_msgs field names); R = I, P = [K | 0]; d, distortion_model: the held lens
        (a DistortedPinhole publishes its own)."""
        if self.lens is not None:
            d, distortion_model = list(self.lens.coeffs), self.lens.model
        return {"width": self.width, "height": self.height, "distortion_model": distortion_model,
                "d": [float(x) for x in (d if d is not None else [0.0] * 5)],
                "k": [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0],
                "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                "p": [self.fx, 0.0, self.cx, 0.0, 0.0, self.fy, self.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
                "frame_id": frame_id}

    def camera_info_and_residual(self, frame_id: str = "", d: list[float] | None = None,
                                 distortion_model: str = "plumb_bob") -> tuple[dict, None]:
        return self.to_camera_info(frame_id, d, distortion_model), None

    @classmethod
    def load_yaml(cls, path: str | Path) -> PinholeCamera:
        """Read a ROS camera_info YAML file (camera_calibration_parsers format)."""
        from selfcal_ros.core.cameras.calib_file import read_camera_info_yaml   # it validates with this class

        return cls.from_camera_info(read_camera_info_yaml(path))

    def save_yaml(self, path: str | Path, camera_name: str = "camera", d: list[float] | None = None,
                  distortion_model: str = "plumb_bob") -> None:
        """Write a ROS camera_info YAML file atomically."""
        from selfcal_ros.core.cameras.calib_file import write_camera_info_yaml   # it validates with this class

        write_camera_info_yaml(path, self.camera_info_and_residual("", d, distortion_model)[0], camera_name)

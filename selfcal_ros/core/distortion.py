"""Lens distortion of a pinhole camera, as a ROS CameraInfo carries it: `plumb_bob` and `rational_polynomial`.

A ROS camera publishes its raw, distorted image with CameraInfo D. The calibrator learns K under a held D: the
tracks stay in raw pixels (KLT runs on the raw image), and every solve sees them undistorted with the K it starts
from, so the K and D it publishes belong together. Distortion acts on normalised coordinates (x = K^-1 p), so
undistorting needs a K: a round uses its warm start, and across rounds K and the undistortion agree at the
fixed point. Pure numpy + OpenCV (OpenCV's coefficient order is ROS's: k1 k2 p1 p2 k3 [k4 k5 k6]).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from selfcal_ros.errors import UserError

# CameraInfo distortion_model -> number of D coefficients the model has
MODELS = {"plumb_bob": 5, "rational_polynomial": 8}
# OpenCV's default of 5 fixed-point iterations leaves 0.25 px at the corners of a k1 = -0.28 lens (measured at
# 640x192); this converges to 1e-12 px.
_UNDISTORT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


@dataclass(frozen=True)
class LensDistortion:
    """model: a key of MODELS; coeffs: its D, in the CameraInfo order."""
    model: str
    coeffs: tuple[float, ...]

    @classmethod
    def from_camera_info(cls, info: dict) -> LensDistortion | None:
        """CameraInfo plain data -> its distortion, or None for none (an empty or all-zero D).

        UserError (one line) for a model the pinhole calibrator does not support or a D of the wrong length."""
        model = str(info.get("distortion_model") or "plumb_bob")
        d = [float(x) for x in (info.get("d") or [])]
        if not any(d):
            return None
        if model not in MODELS:
            raise UserError(f"distortion_model {model!r} is not supported with camera_model pinhole (supported: "
                            f"{', '.join(MODELS)}; a fisheye needs camera_model ucm, eucm or ds)")
        if len(d) != MODELS[model]:
            raise UserError(f"distortion_model {model} needs {MODELS[model]} D coefficients, got {len(d)}")
        if not all(np.isfinite(d)):
            raise UserError(f"distortion D must be finite, got {d}")
        return cls(model, tuple(d))

    @property
    def cv(self) -> np.ndarray:
        """(5,) or (8,) float64: the coefficients as OpenCV takes them."""
        return np.asarray(self.coeffs, np.float64)

    def undistort(self, pts: np.ndarray, K: np.ndarray) -> np.ndarray:
        """(N, 2) raw pixels -> (N, 2) pixels of the undistorted pinhole camera with the same K (3, 3)."""
        if len(pts) == 0:
            return np.zeros((0, 2), np.float64)
        src = np.asarray(pts, np.float64).reshape(-1, 1, 2)
        return cv2.undistortPoints(src, K, self.cv, None, K, criteria=_UNDISTORT).reshape(-1, 2)

    def distort(self, pts: np.ndarray, K: np.ndarray) -> np.ndarray:
        """(N, 2) undistorted pinhole pixels -> (N, 2) raw pixels (the lens applied), for the same K (3, 3)."""
        if len(pts) == 0:
            return np.zeros((0, 2), np.float64)
        x = np.linalg.solve(K, np.c_[np.asarray(pts, np.float64), np.ones(len(pts))].T).T
        return self.project(x, K)

    def project(self, X: np.ndarray, K: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points (z > 0) -> (N, 2) raw pixels."""
        out, _ = cv2.projectPoints(np.asarray(X, np.float64).reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K,
                                   self.cv)
        return out.reshape(-1, 2)

    def rays(self, K: np.ndarray, width: int, height: int) -> np.ndarray:
        """(3, H, W) float32 z = 1 rays of every raw pixel centre (what the renderer casts for this lens)."""
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        src = np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2)
        x = cv2.undistortPoints(src, K, self.cv, criteria=_UNDISTORT).reshape(-1, 2)
        return np.stack([x[:, 0], x[:, 1], np.ones(len(x))]).reshape(3, height, width).astype(np.float32)


__all__ = ["LensDistortion", "MODELS"]

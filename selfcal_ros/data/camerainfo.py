"""Intrinsics as CameraInfo plain data (the dict of sensor_msgs/CameraInfo field names) and seeded K perturbation."""
from __future__ import annotations

import numpy as np

from selfcal_ros.core.cameras.pinhole import PinholeCamera

# KITTI raw 2011_09_26 rectified colour camera (P_rect_02) at its 1242x375 size: the default synthetic camera.
KITTI_K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.8540], [0.0, 0.0, 1.0]])
KITTI_SIZE = (1242, 375)


def make_K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


PRINCIPAL_POINT_SHARE = 0.2  # principal point error as a share of the focal error (see perturb_K)


def perturb_K(K: np.ndarray, error: float, seed: int) -> np.ndarray:
    """A wrong nominal K: focal length off by `error` (fx and fy together), principal point off by
    PRINCIPAL_POINT_SHARE * `error` of its own value (each axis its own seeded direction).

    Why this shape: a wrong focal length (datasheet value, focus or heat drift) scales fx and fy alike and keeps
    the pixel aspect, which is what the calibrator's default aspect tie assumes; a principal point taken as the
    image centre or from an old calibration is typically off by 1-3 % of the image size, not by the focal error
    (15 % -> fx, fy 15 %, cx, cy 3 %: 9.4 px and 2.7 px on the 640x192 synthetic camera)."""
    if error < 0 or not np.isfinite(error):
        raise ValueError(f"nominal error must be a finite fraction >= 0, got {error}")
    if error == 0:
        return np.array(K, np.float64)
    signs = np.where(np.random.default_rng([int(seed), 0x5E1F]).uniform(size=4) < 0.5, -1.0, 1.0)
    out = np.array(K, np.float64)
    for s, share, (r, c) in zip((signs[0], signs[0], signs[2], signs[3]), (1.0, 1.0) + (PRINCIPAL_POINT_SHARE,) * 2,
                                ((0, 0), (1, 1), (0, 2), (1, 2))):
        out[r, c] *= 1.0 + s * share * error
    return out


def camera_info_dict(K: np.ndarray, width: int, height: int, frame_id: str = "camera",
                     d: list[float] | None = None, distortion_model: str = "plumb_bob") -> dict:
    """CameraInfo plain data of K (3, 3, no skew) and D: PinholeCamera.to_camera_info, the one codec."""
    return PinholeCamera.from_K(K, int(width), int(height)).to_camera_info(frame_id, d, distortion_model)


def K_from_camera_info(info: dict) -> np.ndarray:
    """(3, 3) K of a CameraInfo plain-data dict."""
    return np.asarray(info["k"], np.float64).reshape(3, 3)

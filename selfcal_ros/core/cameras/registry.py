"""The camera models by name (the `camera_model` parameter): pinhole, and the fisheyes ucm, eucm and ds.

A camera of any of them from parameter values, from CameraInfo plain data, or from a calibration YAML, so that the
calibrator, the session and the replay build cameras without asking which kind they hold. `equidistant`
(Kannala-Brandt) is how ROS carries a fisheye: a fisheye model is fitted to it on the way in and out.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from selfcal_ros.core.cameras.calib_file import read_camera_info_yaml
from selfcal_ros.core.cameras.models import PARAM_NAMES
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.cameras.base import Camera
from selfcal_ros.core.cameras.fisheye_models import FISHEYE_MODELS
from selfcal_ros.core.cameras.fisheye import DEFAULT_FOV_DEG, EQUIDISTANT, FisheyeCamera
from selfcal_ros.errors import UserError

CAMERA_TYPES: dict[str, type[Camera]] = {"pinhole": PinholeCamera, **{m: FisheyeCamera for m in FISHEYE_MODELS}}


def camera_type(name: str) -> type[Camera]:
    """The Camera class of a camera_model name (UserError for an unknown one)."""
    if name not in CAMERA_TYPES:
        raise UserError(f"unknown camera model {name!r} (known: {', '.join(sorted(CAMERA_TYPES))})")
    return CAMERA_TYPES[name]


def camera_from_values(name: str, width: int, height: int, values: dict[str, Any],
                       fov_deg: float = DEFAULT_FOV_DEG) -> Camera:
    """A `name` camera from its parameters by name (fx, fy, cx, cy, then a fisheye's shape)."""
    if camera_type(name) is PinholeCamera:
        return PinholeCamera(width, height, **{n: values[n] for n in PARAM_NAMES})
    return FisheyeCamera.from_dict(name, width, height, values, fov_deg)


def camera_from_info(info: dict, name: str, fov_deg: float = DEFAULT_FOV_DEG) -> Camera:
    """The starting camera of `name` from CameraInfo plain data: a PinholeCamera for pinhole (K as is; UserError
    for an `equidistant` camera_info, a fisheye), else the fisheye model fitted to the `equidistant` camera_info
    (UserError for any other distortion model)."""
    if camera_type(name) is PinholeCamera:
        if info.get("distortion_model") == EQUIDISTANT:
            raise UserError(f"camera_info is {EQUIDISTANT} (a fisheye) but camera_model is pinhole; set "
                            "camera_model ucm, eucm or ds")
        return PinholeCamera.from_camera_info(info)
    return FisheyeCamera.from_camera_info(info, name, fov_deg)


def camera_from_yaml(path: str | Path, name: str) -> Camera:
    """A calibration file (ROS camera_info YAML) as a `name` camera: a fisheye's native parameters when the file
    holds them, else fitted to its equidistant K, D."""
    if camera_type(name) is PinholeCamera:
        return PinholeCamera.from_camera_info(read_camera_info_yaml(path))
    return FisheyeCamera.load_yaml(path, name)

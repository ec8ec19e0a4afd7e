"""Type names shared by the calibrator and its estimators, and the one-line text of a camera in their reasons."""
from __future__ import annotations

from typing import Callable

import torch

from selfcal_ros.core.camera import PinholeCamera
from selfcal_ros.core.fisheye_camera import FisheyeCamera

DepthFn = Callable[[torch.Tensor], torch.Tensor]  # (B, 3, h, w) in [0, 1] -> (B, 1, h, w) z-depth
# A pinhole K, or a fisheye camera (ucm / eucm / ds) with its native parameters; both at one image size.
Camera = PinholeCamera | FisheyeCamera


def fmt_camera(cam: Camera) -> str:
    """'fx .. fy .. cx .. cy ..' (px, two decimals): how a hold reason names the K it keeps."""
    return f"fx {cam.fx:.2f} fy {cam.fy:.2f} cx {cam.cx:.2f} cy {cam.cy:.2f}"

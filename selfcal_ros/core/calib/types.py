"""Type names shared by the calibrator and its estimators, and the one-line text of a camera in their reasons."""
from __future__ import annotations

from typing import Callable

import torch

from selfcal_ros.core.cameras.base import Camera

DepthFn = Callable[[torch.Tensor], torch.Tensor]  # (B, 3, h, w) in [0, 1] -> (B, 1, h, w) z-depth
__all__ = ["Camera", "DepthFn", "fmt_camera"]


def fmt_camera(cam: Camera) -> str:
    """'fx .. fy .. cx .. cy ..' (px, two decimals): how a hold reason names the K it keeps."""
    return f"fx {cam.fx:.2f} fy {cam.fy:.2f} cx {cam.cx:.2f} cy {cam.cy:.2f}"

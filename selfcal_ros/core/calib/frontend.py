"""The front end's image work: a frame to the net tensor and the tracking grey, a known depth to the net size, and
a fisheye's image circle measured from the keyframes themselves."""
from __future__ import annotations

import threading

import cv2
import numpy as np
import torch

from selfcal_ros.core.cameras.fisheye import lens_mask_from_max


def to_net_tensor(image: np.ndarray, width: int, height: int) -> tuple[torch.Tensor, np.ndarray]:
    """(H, W, 3) uint8 RGB -> ((3, height, width) float32 [0, 1], (height, width) uint8 grey)."""
    small = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    grey = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)
    return torch.from_numpy(small).permute(2, 0, 1).float().div_(255.0), grey


def resize_nearest(depth: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) -> (height, width): the source pixel nearest each target pixel's centre (no blending across depth
    edges). Why not cv2.INTER_NEAREST: it takes floor(i * scale), up to a source pixel up-left of the centre, and
    that shift biased K (measured, true depth and pose, DS 640x480 -> 256x192: fx +1.34 % / cy -0.49 px, with
    centre sampling +0.72 % / +0.03 px)."""
    H, W = depth.shape[:2]
    xs = np.clip(np.round((np.arange(width) + 0.5) * W / width - 0.5), 0, W - 1).astype(np.intp)
    ys = np.clip(np.round((np.arange(height) + 0.5) * H / height - 0.5), 0, H - 1).astype(np.intp)
    return np.ascontiguousarray(depth[ys][:, xs])


def track_grey(image: np.ndarray, max_width: int) -> np.ndarray:
    """(H, W, 3) RGB -> grey at the tracking size: the image size, downscaled to at most max_width (0: no cap)."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    h, w = grey.shape
    if max_width and w > max_width:
        grey = cv2.resize(grey, (max_width, max(1, round(h * max_width / w))), interpolation=cv2.INTER_AREA)
    return grey


class ImageCircle:
    """A fisheye's image circle at the net size: the running maximum brightness of the keyframes, thresholded. Why
    measured and not derived from K: it is fixed in the image, while a circle from a K estimate would move with it.

    add() from the intake thread, mask() from the worker: the accumulator is guarded by its own lock."""

    def __init__(self, width: int, height: int) -> None:
        self.width, self.height = width, height
        self._lock = threading.Lock()
        self._lit: torch.Tensor | None = None       # (h, w) max over keyframes of the brightest channel, [0, 1]
        self._count = 0
        self._mask: tuple[int, torch.Tensor] | None = None

    def add(self, tensor: torch.Tensor) -> None:
        """A keyframe's (3, h, w) [0, 1] net tensor."""
        lit = tensor.amax(0)
        with self._lock:
            self._lit = lit if self._lit is None else torch.maximum(self._lit, lit)
            self._count += 1

    def clear(self) -> None:
        """A new image size: the circle is measured afresh."""
        with self._lock:
            self._lit = None

    def mask(self, device: torch.device) -> torch.Tensor:
        """(1, 1, h, w) bool: inside the circle (all True before the first keyframe)."""
        with self._lock:
            lit, count = self._lit, self._count
        if self._mask is None or self._mask[0] != count:
            mask = (lens_mask_from_max(lit * 255.0) if lit is not None
                    else torch.ones(self.height, self.width, dtype=torch.bool))
            self._mask = (count, mask.reshape(1, 1, self.height, self.width).to(device))
        return self._mask[1]

"""Clips: time-ordered frames of one camera with its K, from the synthetic generator, KITTI raw or ROS 2 bags.

A clip hands out frames by index, already resized to the network size, so the triplet dataset does not care where
they come from. K is the calibration the data *claims* (the nominal); `K_true` is the truth when it is known.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.errors import UserError


def resize_rgb(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, 3) uint8 -> (height, width, 3) uint8; INTER_AREA when shrinking avoids aliasing."""
    if img.shape[1] == width and img.shape[0] == height:
        return img
    shrink = width < img.shape[1]
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


@dataclass
class Clip:
    """Frames of one camera. Subclasses implement `image` (and `depth` when ground truth exists).

    camera: the nominal calibration (None when the data has none), truth: the true one (None when unknown); both
    at any size (PinholeCamera carries its own) and scaled by the user.
    centers: frame indices that may be the target of a (t-1, t, t+1) triplet.
    """
    name: str
    camera: PinholeCamera
    centers: list[int]
    truth: PinholeCamera | None = None
    native_size: tuple[int, int] | None = None  # (width, height) of the recorded images

    def image(self, i: int, width: int, height: int) -> np.ndarray:  # pragma: no cover - abstract
        """Frame i as (height, width, 3) uint8 RGB."""
        raise NotImplementedError

    def depth(self, i: int) -> np.ndarray | None:
        """Ground-truth z-depth (H, W) float32 metres at native size, 0 where unknown; None without ground truth."""
        return None


@dataclass
class ArrayClip(Clip):
    """Frames held in memory: (N, H, W, 3) uint8, optional (N, H, W) float32 depth."""
    images: np.ndarray = field(default=None, repr=False)
    depths: np.ndarray | None = field(default=None, repr=False)
    poses: np.ndarray | None = field(default=None, repr=False)  # (N, 4, 4) T_world_cam when known

    def relative_pose(self, src: int, tgt: int) -> np.ndarray | None:
        """T_src_tgt (4, 4): maps points of camera `tgt` into camera `src`; None without ground truth."""
        if self.poses is None:
            return None
        return np.linalg.inv(self.poses[src]) @ self.poses[tgt]

    def image(self, i: int, width: int, height: int) -> np.ndarray:
        return resize_rgb(self.images[i], width, height)

    def depth(self, i: int) -> np.ndarray | None:
        return None if self.depths is None else self.depths[i]


@dataclass
class FileClip(Clip):
    """Frames read from image files on demand (KITTI raw); paths[i] is frame i (None where absent)."""
    paths: dict[int, Path] = field(default_factory=dict, repr=False)
    depth_fn: object = field(default=None, repr=False)  # callable(i) -> (H, W) depth, or None

    def image(self, i: int, width: int, height: int) -> np.ndarray:
        path = self.paths.get(i)
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR) if path is not None else None
        if bgr is None:
            raise UserError(f"cannot read image {path}")
        return resize_rgb(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), width, height)

    def depth(self, i: int) -> np.ndarray | None:
        return None if self.depth_fn is None else self.depth_fn(i)


def all_centers(count: int) -> list[int]:
    """Every frame that has a neighbour on both sides."""
    return list(range(1, count - 1))


def gap_free_centers(stamps: np.ndarray, max_gap_s: float) -> list[int]:
    """Centers whose neighbours are at most max_gap_s away (a dropped-frame gap breaks a triplet)."""
    dt = np.diff(np.asarray(stamps, dtype=np.float64))
    ok = (dt > 0) & (dt <= max_gap_s)
    return [i for i in range(1, len(stamps) - 1) if ok[i - 1] and ok[i]]

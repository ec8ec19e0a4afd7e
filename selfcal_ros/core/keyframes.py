"""Keyframe selection by measured image motion, and the bounded buffer of (t-1, t, t+1) keyframe triplets.

Torch-free except for the tensors the buffer stores; no ROS.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

# Below this many tracked corners the flow median is meaningless (sky, blank wall): fall back to a pixel difference.
_MIN_TRACKS = 12
_MIN_MEAN_ABS_DIFF = 1.5  # grey levels; fallback motion threshold


MIN_CONTRAST = 2.0          # grey-level std below which a frame is blank (black, white, lens cap)
MAX_CLIPPED = 0.9           # fraction of pixels at 0 or 255 above which a frame is over/under-exposed


def frame_problem(image: np.ndarray) -> str | None:
    """Why an (H, W, 3) uint8 RGB frame carries no usable texture (None when it does).

    Why: the keyframe selector's fallback counts a black frame as big motion, and a triplet around it would
    fine-tune K on a pose net's guess over an empty image. Checked on a 1/8 subsample: ~0.1 ms at 1242x375."""
    g = image[::8, ::8].mean(axis=2)
    std = float(g.std())
    if std < MIN_CONTRAST:
        return f"blank frame (mean grey {g.mean():.0f}, contrast {std:.1f} < {MIN_CONTRAST:g})"
    clipped = float(np.mean((g <= 2) | (g >= 253)))
    if clipped > MAX_CLIPPED:
        return f"over/under-exposed frame ({100 * clipped:.0f} % of pixels clipped)"
    return None


def image_motion(prev_grey: np.ndarray, grey: np.ndarray) -> float:
    """Median sparse optical-flow magnitude (px) from prev_grey to grey, both (h, w) uint8.

    Returns NaN when too few corners can be tracked."""
    pts = cv2.goodFeaturesToTrack(prev_grey, maxCorners=150, qualityLevel=0.01, minDistance=4, blockSize=5)
    if pts is None or len(pts) < _MIN_TRACKS:
        return float("nan")
    nxt, status, _ = cv2.calcOpticalFlowPyrLK(prev_grey, grey, pts, None, winSize=(15, 15), maxLevel=2)
    ok = status.reshape(-1) == 1
    if ok.sum() < _MIN_TRACKS:
        return float("nan")
    return float(np.median(np.linalg.norm((nxt - pts).reshape(-1, 2)[ok], axis=1)))


class KeyframeSelector:
    """Keeps a frame when it moved at least `min_motion_px` (net-size pixels) from the last keyframe.

    Comparing with the last *kept* frame (not the previous one) lets slow motion accumulate into a keyframe."""

    def __init__(self, min_motion_px: float) -> None:
        self.min_motion_px = min_motion_px
        self._last: np.ndarray | None = None

    def reset(self) -> None:
        self._last = None

    def offer(self, grey: np.ndarray) -> tuple[bool, float]:
        """grey (h, w) uint8 at the net size -> (keep as keyframe?, measured motion px; NaN = untrackable)."""
        if self._last is None or self._last.shape != grey.shape:
            self._last = grey
            return True, float("nan")
        motion = image_motion(self._last, grey)
        if np.isnan(motion):
            keep = float(np.mean(cv2.absdiff(self._last, grey))) >= _MIN_MEAN_ABS_DIFF
        else:
            keep = motion >= self.min_motion_px
        if keep:
            self._last = grey
        return keep, motion


@dataclass(eq=False)
class Keyframe:
    index: int
    stamp: float
    image: Any            # (3, h, w) float32 torch tensor in [0, 1] at the net size
    depth: Any = None     # (1, h, w) known z-depth (sensor / ground truth), else None
    pose: Any = None      # (4, 4) known T_world_cam, else None
    geo_rot: tuple[float, float] | None = None   # (|pitch|, |yaw|) deg from the previous keyframe, image geometry
    grey: Any = None      # (H', W') uint8 at the tracking size (bundle estimator), else None


@dataclass(eq=False)
class Triplet:
    id: int
    frames: tuple[Keyframe, Keyframe, Keyframe]   # (t-1, t, t+1); the target is frames[1]
    held_out: bool
    depth: Any = None     # (1, h, w) cached frozen depth of the target, filled once by the calibrator
    cache: dict = field(default_factory=dict)

    @property
    def stamp(self) -> float:
        return self.frames[1].stamp


class TripletBuffer:
    """The most recent `capacity` triplets of consecutive keyframes whose gaps are all <= `max_gap_s`.

    Every `holdout_every`-th triplet is held out of training and only used by the gate's A/B test, so the test
    scores K on frames the fine-tuning never saw."""

    def __init__(self, capacity: int, max_gap_s: float, holdout_every: int = 4) -> None:
        self.capacity, self.max_gap_s, self.holdout_every = capacity, max_gap_s, holdout_every
        self.triplets: deque[Triplet] = deque()
        self._chain: list[Keyframe] = []
        self._next_id = 0
        self.gaps = 0   # chains broken by a time gap

    def clear(self) -> None:
        self.triplets.clear()
        self._chain = []

    def break_chain(self) -> None:
        """The next keyframe starts a new chain (no triplet spans the break)."""
        self._chain = []

    def push(self, kf: Keyframe) -> Triplet | None:
        """Append a keyframe; returns the triplet it completes, if any."""
        if self._chain and kf.stamp - self._chain[-1].stamp > self.max_gap_s:
            self.gaps += 1
            self._chain = []
        self._chain = (self._chain + [kf])[-3:]
        if len(self._chain) < 3:
            return None
        held = self.holdout_every > 0 and self._next_id % self.holdout_every == self.holdout_every - 1
        t = Triplet(self._next_id, (self._chain[0], self._chain[1], self._chain[2]), held)
        self._next_id += 1
        self.triplets.append(t)
        while len(self.triplets) > self.capacity:
            self.triplets.popleft()
        return t

    def discard(self, drop: list[Triplet]) -> None:
        """Remove these triplets (e.g. ones whose depth came out non-finite)."""
        ids = {id(t) for t in drop}
        self.triplets = deque(t for t in self.triplets if id(t) not in ids)

    def train(self) -> list[Triplet]:
        return [t for t in self.triplets if not t.held_out]

    def held_out(self, n: int) -> list[Triplet]:
        """The `n` most recent held-out triplets, oldest first."""
        return [t for t in self.triplets if t.held_out][-n:]

    def __len__(self) -> int:
        return len(self.triplets)

"""Geometric initial pose of a frame pair: sparse optical flow + PnP against the frozen depth.

Why: the photometric loss is only locally convex in the pose; started from a poor pose-net guess, the
per-triplet pose refinement settles where translation absorbs the rotation error (measured on synthetic turns with
the bundled model: loss 3x higher than from the true pose, K biased by 10-25 %). Tracked corners back-projected
with the frozen depth and the current K give a RANSAC PnP pose whose rotation is right to the K error, and the
depth net's own scale comes with it, which the joint K + pose refinement then only has to polish.
"""
from __future__ import annotations

import cv2
import numpy as np

MIN_POINTS = 12


def track(grey_a: np.ndarray, grey_b: np.ndarray, max_points: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """Corners of a tracked into b with a forward-backward check -> (N, 2) in a, (N, 2) in b, float32 pixels."""
    pts = cv2.goodFeaturesToTrack(grey_a, max_points, 0.01, 4, blockSize=5)
    if pts is None or len(pts) < MIN_POINTS:
        return np.empty((0, 2), np.float32), np.empty((0, 2), np.float32)
    lk = dict(winSize=(15, 15), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    fwd, ok1, _ = cv2.calcOpticalFlowPyrLK(grey_a, grey_b, pts, None, **lk)
    back, ok2, _ = cv2.calcOpticalFlowPyrLK(grey_b, grey_a, fwd, None, **lk)
    good = (ok1[:, 0] == 1) & (ok2[:, 0] == 1) & (np.linalg.norm((back - pts)[:, 0], axis=1) < 0.5)
    return pts[good, 0], fwd[good, 0]


def tracked_with_values(grey_tgt: np.ndarray, grey_src: np.ndarray, values_tgt: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Corners tracked from target to source and the target map (depth or range) at them, float64; None when
    fewer than MIN_POINTS tracks survive. -> (N, 2) in target, (N, 2) in source, (N,) values."""
    p_tgt, p_src = track(grey_tgt, grey_src)
    if len(p_tgt) < MIN_POINTS:
        return None
    h, w = values_tgt.shape
    ui = np.clip(np.round(p_tgt[:, 0]).astype(int), 0, w - 1)
    vi = np.clip(np.round(p_tgt[:, 1]).astype(int), 0, h - 1)
    return p_tgt, p_src, values_tgt[vi, ui].astype(np.float64)


def pnp_pose(grey_tgt: np.ndarray, grey_src: np.ndarray, depth_tgt: np.ndarray,
             K: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """T_src_tgt as (rotation vector (3,), translation (3,)) in the depth's units, or None when too few inliers.

    grey_* (h, w) uint8, depth_tgt (h, w) z-depth of the target, K (3, 3) at that size."""
    tracked = tracked_with_values(grey_tgt, grey_src, depth_tgt)
    if tracked is None:
        return None
    p_tgt, p_src, z = tracked
    keep = np.isfinite(z) & (z > 0)
    if keep.sum() < MIN_POINTS:
        return None
    rays = np.linalg.solve(K, np.stack([p_tgt[keep, 0], p_tgt[keep, 1], np.ones(int(keep.sum()))]).astype(np.float64))
    got = pnp_inliers((rays * z[keep]).T, p_src[keep].astype(np.float64), K)
    return None if got is None else got[:2]


def pnp_inliers(X: np.ndarray, q: np.ndarray, K: np.ndarray, threshold_px: float = 1.0
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """RANSAC PnP of points X (N, 3) in the target camera seen at pixels q (N, 2) of the source, K (3, 3)
    -> (rotation vector (3,), translation (3,), inlier mask (N,)) of T_src_tgt, or None when too few inliers."""
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(X.astype(np.float64), q.astype(np.float64), K.astype(np.float64),
                                                 None, iterationsCount=100, reprojectionError=threshold_px,
                                                 confidence=0.99, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or inliers is None or len(inliers) < MIN_POINTS:
        return None
    mask = np.zeros(len(X), bool)
    mask[inliers[:, 0]] = True
    return rvec[:, 0], tvec[:, 0], mask

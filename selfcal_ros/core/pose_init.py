"""Geometric initial pose of a frame pair: sparse optical flow + PnP against the frozen depth.

Why: the photometric loss is only locally convex in the pose; started from a poor pose-net guess, the
per-triplet pose refinement settles where translation absorbs the rotation error (measured on synthetic turns with
the bundled model: loss 3x higher than from the true pose, K biased by 10-25 %). Tracked corners back-projected
with the frozen depth and the current K give a RANSAC PnP pose whose rotation is right to the K error, and the
depth net's own scale comes with it, which the joint K + pose refinement then only has to polish.

Any Camera: the corners are lifted through its unprojection, and the source corners are put on the normalised
z = 1 plane (`Camera.normalised`, K = identity) where PnP and the essential matrix work unchanged, with their pixel
thresholds divided by fx. For a fisheye only the central rays are used there (the plane stretches the periphery).
"""
from __future__ import annotations

import cv2
import numpy as np

from selfcal_ros.core.cameras.base import Camera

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


def inside_circle(lens: np.ndarray | None, pts: np.ndarray, margin: int = 3) -> np.ndarray:
    """(N,) bool: pts (N, 2) at least `margin` px inside the (h, w) bool image circle (rim corners are not scene);
    all True without one (None)."""
    if lens is None:
        return np.ones(len(pts), bool)
    inner = cv2.erode(lens.astype(np.uint8), np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)) > 0
    h, w = inner.shape
    ui = np.clip(np.round(pts[:, 0]).astype(int), 0, w - 1)
    vi = np.clip(np.round(pts[:, 1]).astype(int), 0, h - 1)
    return inner[vi, ui]


def pnp_pose(grey_tgt: np.ndarray, grey_src: np.ndarray, depth_tgt: np.ndarray, camera: Camera,
             lens: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """T_src_tgt as (rotation vector (3,), translation (3,)) in the depth's units, or None when too few inliers.

    grey_* (h, w) uint8, depth_tgt (h, w) of the target as `camera` pairs it (z-depth, or range for a fisheye),
    camera at (w, h), lens (h, w) bool: a fisheye's image circle (None: the whole image)."""
    tracked = tracked_with_values(grey_tgt, grey_src, depth_tgt)
    if tracked is None:
        return None
    p_tgt, p_src, depth = tracked
    X, ok_t = camera.lift(p_tgt, depth)
    q_src, ok_s = camera.normalised(p_src)
    keep = ok_t & ok_s & inside_circle(lens, p_tgt) & inside_circle(lens, p_src)
    if keep.sum() < MIN_POINTS:
        return None
    got = pnp_inliers(X[keep], q_src[keep], np.eye(3), threshold_px=1.0 / max(camera.fx, 1e-6))
    return None if got is None else got[:2]


def rotation_rates(prev_grey: np.ndarray, grey: np.ndarray, camera: Camera, lens: np.ndarray | None = None
                   ) -> tuple[float, float] | None:
    """(|pitch|, |yaw|) in degrees between two (h, w) uint8 frames from the essential matrix of tracked corners
    on the normalised plane, camera at that size; None when it cannot be estimated. An image-geometry cross-check
    of the pose net's rotation: a pose net that hallucinates yaw on straight driving must not make fx look
    observable."""
    a, b = track(prev_grey, grey)
    if len(a) < 20:
        return None
    qa, oka = camera.normalised(a)
    qb, okb = camera.normalised(b)
    keep = oka & okb & inside_circle(lens, a) & inside_circle(lens, b)
    if keep.sum() < 20:
        return None
    thr = 1.0 / max(camera.fx, 1e-6)     # 1 px at the image centre, on the z = 1 plane
    E, inl = cv2.findEssentialMat(qa[keep], qb[keep], np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=thr)
    if E is None or E.shape != (3, 3):
        return None
    _, R, _, _ = cv2.recoverPose(E, qa[keep], qb[keep], np.eye(3), mask=inl)
    rvec = cv2.Rodrigues(R)[0].reshape(3)
    return float(abs(np.degrees(rvec[0]))), float(abs(np.degrees(rvec[1])))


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

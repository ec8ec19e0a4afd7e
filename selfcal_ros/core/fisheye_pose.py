"""Image-geometry poses and rotation rates for fisheye cameras: the pinhole tools of pose_init / keyframes on rays.

Why: PnP and the essential matrix need pinhole image points. A fisheye's tracked pixels are unprojected by the
camera model into unit rays; the rays within MAX_ANGLE_DEG of the axis are put on the z = 1 plane (K = identity),
where those tools work unchanged, with their pixel thresholds divided by fx. The periphery is left out: there the
z = 1 plane stretches a pixel of error into a large one (tan 80 deg = 5.7) and rays beyond 90 deg have no z = 1 point.
"""
from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
import torch

from selfcal_ros.core.fisheye_camera import FisheyeCamera
from selfcal_ros.core.pose_init import MIN_POINTS, track, tracked_with_values

MAX_ANGLE_DEG = 60.0


def unit_rays(model: Any, params: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """pts (N, 2) pixels, params (P,) of the CameraModel -> (unit rays (N, 3) float64, ok (N,) bool: inside the
    model's image domain, finite)."""
    pix, prm = torch.from_numpy(np.asarray(pts, np.float64).T)[None], torch.from_numpy(np.asarray(params))[None]
    rays = model.unproject(pix, prm)[0].numpy().T
    ok = model.unproject_valid(pix, prm)[0, 0].numpy() & np.isfinite(rays).all(1)
    norm = np.linalg.norm(rays, axis=1, keepdims=True)
    return rays / np.where(norm > 0, norm, 1.0), ok


def _rays(cam: FisheyeCamera, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """unit_rays of a FisheyeCamera."""
    return unit_rays(cam.camera_model, cam.tensor()[0].numpy(), pts)


def _plane(rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """unit rays (N, 3) -> (z = 1 points (N, 2), ok (N,): within MAX_ANGLE_DEG of the axis)."""
    ok = rays[:, 2] > math.cos(math.radians(MAX_ANGLE_DEG))
    z = np.where(ok, rays[:, 2], 1.0)
    return rays[:, :2] / z[:, None], ok


def _inside(lens: np.ndarray | None, pts: np.ndarray, margin: int = 3) -> np.ndarray:
    """(N,) bool: pts (N, 2) at least `margin` px inside the (h, w) bool image circle (rim corners are not scene)."""
    if lens is None:
        return np.ones(len(pts), bool)
    inner = cv2.erode(lens.astype(np.uint8), np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)) > 0
    h, w = inner.shape
    ui = np.clip(np.round(pts[:, 0]).astype(int), 0, w - 1)
    vi = np.clip(np.round(pts[:, 1]).astype(int), 0, h - 1)
    return inner[vi, ui]


def pnp_pose_model(grey_tgt: np.ndarray, grey_src: np.ndarray, range_tgt: np.ndarray, cam: FisheyeCamera,
                   lens: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """T_src_tgt as (rotation vector (3,), translation (3,)) in the range's units, or None (too few inliers).

    grey_* (h, w) uint8, range_tgt (h, w) distance along the ray of the target, cam at (w, h), lens (h, w) bool."""
    tracked = tracked_with_values(grey_tgt, grey_src, range_tgt)
    if tracked is None:
        return None
    p_tgt, p_src, r = tracked
    rays_t, ok_t = _rays(cam, p_tgt)
    rays_s, ok_s = _rays(cam, p_src)
    q_src, ok_p = _plane(rays_s)
    keep = np.isfinite(r) & (r > 0) & ok_t & ok_s & ok_p & _inside(lens, p_tgt) & _inside(lens, p_src)
    if keep.sum() < MIN_POINTS:
        return None
    X = rays_t[keep] * r[keep, None]
    thr = 1.0 / max(cam.fx, 1e-6)          # 1 px at the image centre, on the z = 1 plane
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(X, q_src[keep], np.eye(3), None, iterationsCount=100,
                                                 reprojectionError=thr, confidence=0.99,
                                                 flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or inliers is None or len(inliers) < MIN_POINTS:
        return None
    return rvec[:, 0], tvec[:, 0]


def rotation_rates_model(prev_grey: np.ndarray, grey: np.ndarray, cam: FisheyeCamera,
                         lens: np.ndarray | None = None) -> tuple[float, float] | None:
    """(|pitch|, |yaw|) degrees between two (h, w) uint8 fisheye frames from the essential matrix of tracked
    corners on the z = 1 plane (keyframes.rotation_rates for a fisheye); None when it cannot be estimated."""
    a, b = track(prev_grey, grey)
    if len(a) < 20:
        return None
    ra, oka = _rays(cam, a)
    rb, okb = _rays(cam, b)
    qa, pa = _plane(ra)
    qb, pb = _plane(rb)
    keep = oka & okb & pa & pb & _inside(lens, a) & _inside(lens, b)
    if keep.sum() < 20:
        return None
    thr = 1.0 / max(cam.fx, 1e-6)
    E, inl = cv2.findEssentialMat(qa[keep], qb[keep], np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=thr)
    if E is None or E.shape != (3, 3):
        return None
    _, R, _, _ = cv2.recoverPose(E, qa[keep], qb[keep], np.eye(3), mask=inl)
    rvec = cv2.Rodrigues(R)[0].reshape(3)
    return float(abs(np.degrees(rvec[0]))), float(abs(np.degrees(rvec[1])))


__all__ = ["pnp_pose_model", "rotation_rates_model", "MAX_ANGLE_DEG"]

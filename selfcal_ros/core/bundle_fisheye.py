"""The bundle adjustment (core/bundle.py) for fisheye cameras (ucm / eucm / ds): residuals through the camera model
and a PnP start on rays.

Depth here is the range along the model's unit ray (as the fisheye warp uses it). Jacobians: the pose and depth
parts are analytic given d(pixel)/dY, which, like d(residual)/d(parameters), comes from forward differences of
the model's own project / unproject (float64, steps ~1e-6 of each value): any model of cameras/fisheye_models.py works
without hand-derived derivatives, at the cost of 3 + P extra projections per source and iteration.
"""
from __future__ import annotations

from functools import lru_cache
from typing import Any

import cv2
import numpy as np
import torch

from selfcal_ros.core.bundle import MIN_POINTS, Tracks, pose_jacobians, tracked_corners
from selfcal_ros.core.cameras.base import model_rays

_STEP = 1e-6


def _project(model: Any, params: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Y (N, 3) -> pixels (N, 2), valid (N,)."""
    pix, ok = model.project(torch.from_numpy(Y.T)[None], torch.from_numpy(params)[None])
    return pix[0].numpy().T, ok[0, 0].numpy()


def _forward(model: Any, tr: Tracks, params: np.ndarray, R: np.ndarray, t: np.ndarray, log_range: np.ndarray):
    """-> r (N, 4), ok (N, 4), and per source (R X (N, 3), Y (N, 3))."""
    rays, ok_ray = model_rays(model, params, tr.p)
    X = rays * np.exp(log_range)[:, None]
    r, ok, parts = np.empty((len(tr), 4)), np.empty((len(tr), 4), bool), []
    for s in range(2):
        RX = X @ R[s].T
        Y = RX + t[s]
        pix, valid = _project(model, params, Y)
        r[:, 2 * s:2 * s + 2] = pix - tr.q[s]
        ok[:, 2 * s:2 * s + 2] = (valid & ok_ray)[:, None]
        parts.append((RX, Y, pix))
    return r, ok, parts


@lru_cache(maxsize=None)
def model_residuals(model: Any):
    """The bundle's ResidualFn for a fisheye CameraModel (see bundle.ResidualFn)."""

    def residuals(tr: Tracks, params: np.ndarray, R: np.ndarray, t: np.ndarray, log_range: np.ndarray, jac: bool,
                  need: tuple[int, ...] | None = None):
        r, ok, parts = _forward(model, tr, params, R, t, log_range)
        if not jac:
            return r, ok, None, None, None
        n = len(tr)
        Ja, Jm, Jk = np.zeros((n, 4)), np.zeros((n, 4, 12)), np.zeros((n, 4, len(params)))
        for s, (RX, Y, pix) in enumerate(parts):
            h = _STEP * np.maximum(np.linalg.norm(Y, axis=1), 1e-3)
            P = np.empty((n, 2, 3))
            for j in range(3):
                Yj = Y.copy()
                Yj[:, j] += h
                P[:, :, j] = (_project(model, params, Yj)[0] - pix) / h[:, None]
            pose_jacobians(P, RX, Ja[:, 2 * s:2 * s + 2], Jm[:, 2 * s:2 * s + 2, 6 * s:6 * s + 6])
        for i in range(len(params)) if need is None else need:    # a held parameter costs no projection
            step = _STEP * max(abs(float(params[i])), 1.0)
            bumped = params.copy()
            bumped[i] += step
            Jk[:, :, i] = (_forward(model, tr, bumped, R, t, log_range)[0] - r) / step
        return r, ok, Ja, Jm, Jk

    return residuals


def track_triplet_model(greys: tuple[np.ndarray, np.ndarray, np.ndarray], range_: np.ndarray, camera: Any,
                        max_points: int = 300, lens: np.ndarray | None = None) -> Tracks | None:
    """track_triplet for a FisheyeCamera: corners inside the image circle (3 px margin), PnP on the z = 1 plane of
    the central rays (Camera.normalised) for the start poses; every tracked corner whose ray is valid is kept, and the
    bundle's truncated robust loss ignores the ones that do not fit (a wrong nominal bends the periphery)."""
    mask = None
    if lens is not None:
        mask = cv2.erode(lens.astype(np.uint8), np.ones((7, 7), np.uint8))
    got = tracked_corners(greys, range_, max_points, mask)
    if got is None:
        return None
    p, q, rng = got
    rays, ok = camera.unproject(p)
    X = rays * rng[:, None]
    R, t = np.empty((2, 3, 3)), np.empty((2, 3))
    thr = 1.0 / max(camera.fx, 1e-6)
    for s in range(2):
        plane, central = camera.normalised(q[s])
        _, ok_s = camera.unproject(q[s])
        use = ok & central & (rays[:, 2] > 0.2)
        if use.sum() < MIN_POINTS:
            return None
        found, rvec, tvec, inl = cv2.solvePnPRansac(X[use], plane[use], np.eye(3), None, iterationsCount=100,
                                                    reprojectionError=thr, confidence=0.99,
                                                    flags=cv2.SOLVEPNP_ITERATIVE)
        if not found or inl is None or len(inl) < MIN_POINTS:
            return None
        R[s], t[s] = cv2.Rodrigues(rvec)[0], tvec[:, 0]
        ok &= ok_s
    if ok.sum() < MIN_POINTS:
        return None
    log_r = np.log(rng[ok])
    return Tracks(p[ok], q[:, ok], log_r, R, t, log_r.copy())

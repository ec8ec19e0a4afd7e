"""Affine refinement of KLT tracks against each track's birth template.

Why: pyramidal LK matches a translated square window from the previous keyframe. Near points, the road and
large flows deform that window (scale, shear), so LK settles off the true point; measured against the
renderer's truth (corner, 1242x375, movers, noise, exposure), and not drift (LK re-run from the birth frame errs
alike). Fitting the birth patch with an affine warp and a gain and offset (Shi-Tomasi's "good features"
monitoring, as Gauss-Newton over all tracks at once) takes the median error of observations 4+ keyframes old
from 0.35 to 0.20 px (test_affine_klt, corner seed 5; bench/NOTES.md "Session 22").

Pure numpy + OpenCV; all tracks are solved in one batch of cv2.remap calls.
"""
from __future__ import annotations

import cv2
import numpy as np


def patch_offsets(side: int) -> np.ndarray:
    """(side * side, 2) float32 pixel offsets (x, y) of a square patch centred on 0."""
    r = (side - 1) / 2.0
    ys, xs = np.mgrid[0:side, 0:side].astype(np.float32) - r
    return np.stack([xs.ravel(), ys.ravel()], 1)


def _sample(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """image (h, w) float32, xy (N, P, 2) pixels -> (N, P) float32 bilinear samples (edges replicated)."""
    n, p = xy.shape[:2]
    mx = np.ascontiguousarray(xy[..., 0], np.float32).reshape(n, p)
    my = np.ascontiguousarray(xy[..., 1], np.float32).reshape(n, p)
    return cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(n, p)


def sample_templates(grey: np.ndarray, pts: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """grey (h, w) uint8 or float32, pts (N, 2) float32 -> (N, P) float32 patches around each point."""
    if len(pts) == 0:
        return np.zeros((0, len(offsets)), np.float32)
    img = grey.astype(np.float32, copy=False)
    return _sample(img, pts[:, None, :] + offsets[None])


def refine_affine(grey: np.ndarray, templates: np.ndarray, offsets: np.ndarray, pts: np.ndarray,
                  A: np.ndarray, iterations: int = 8, max_shift_px: float = 1.5
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Newton fit of each template T into `grey`: gain * grey(p + A d) + bias = T(d) over the patch offsets d.

    grey (h, w) uint8 at the tracking size; templates (N, P) float32; offsets (P, 2); pts (N, 2) float32: the
    starting points (LK's); A (N, 2, 2) float32: the starting linear warps (the track's last one).
    -> (pts (N, 2), A (N, 2, 2), ok (N,) bool). Where a fit fails (singular, non-finite, the point moved more than
    `max_shift_px` from LK's, a warp that scales or folds by 2x, a residual worse than at the start) that track
    keeps LK's point and its starting warp, with ok False."""
    n = len(pts)
    if n == 0:
        return pts, A, np.zeros(0, bool)
    img = grey.astype(np.float32, copy=False)
    gx_img = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3, scale=1.0 / 8.0)
    gy_img = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3, scale=1.0 / 8.0)
    p = pts.astype(np.float32).copy()
    a = A.astype(np.float32).copy()
    T = templates
    dx, dy = offsets[:, 0][None], offsets[:, 1][None]            # (1, P)

    def warped(p_: np.ndarray, a_: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """-> the patch's pixels (N, P, 2) in `grey` and the image there (N, P)."""
        xy = p_[:, None, :] + offsets[None] @ a_.transpose(0, 2, 1)
        return xy, _sample(img, xy)

    xy, I = warped(p, a)
    # gain and offset matched to the template's mean and spread (exposure between birth and now)
    sd = I.std(1) + 1e-3
    gain = (T.std(1) + 1e-3) / sd
    bias = T.mean(1) - gain * I.mean(1)
    start_rms = np.sqrt(np.mean((gain[:, None] * I + bias[:, None] - T) ** 2, 1))
    for _ in range(iterations):
        gx, gy = _sample(gx_img, xy) * gain[:, None], _sample(gy_img, xy) * gain[:, None]
        J = np.stack([gx, gy, gx * dx, gx * dy, gy * dx, gy * dy, I, np.ones_like(I)], 2)     # (N, P, 8)
        r = gain[:, None] * I + bias[:, None] - T                                            # (N, P)
        Jt = J.transpose(0, 2, 1)
        H = Jt @ J                                                                           # (N, 8, 8)
        H += 1e-6 * np.eye(8, dtype=np.float32) * (np.trace(H, axis1=1, axis2=2)[:, None, None] + 1.0)
        b = (Jt @ r[..., None])[..., 0]
        try:
            step = -np.linalg.solve(H, b[..., None])[..., 0]
        except np.linalg.LinAlgError:
            break
        step = np.where(np.isfinite(step), step, 0.0).astype(np.float32)
        p += step[:, :2]
        a += step[:, 2:6].reshape(n, 2, 2)
        gain += step[:, 6]
        bias += step[:, 7]
        xy, I = warped(p, a)
    rms = np.sqrt(np.mean((gain[:, None] * I + bias[:, None] - T) ** 2, 1))
    sv = np.linalg.svd(a, compute_uv=False)                      # (N, 2)
    ok = (np.isfinite(p).all(1) & np.isfinite(a).all((1, 2)) & np.isfinite(rms)
          & (np.linalg.norm(p - pts, axis=1) <= max_shift_px) & (sv.min(1) > 0.5) & (sv.max(1) < 2.0)
          & (np.linalg.det(a) > 0) & (rms <= start_rms) & (gain > 0.25) & (gain < 4.0))
    p[~ok] = pts[~ok]
    a[~ok] = A[~ok]
    return p, a, ok


def template_ncc(grey: np.ndarray, templates: np.ndarray, offsets: np.ndarray, pts: np.ndarray,
                 A: np.ndarray) -> np.ndarray:
    """Normalised cross-correlation of each template with `grey` warped by (pts, A): 1 is a perfect match up to gain
    and offset. grey (h, w) uint8; templates (N, P); offsets (P, 2); pts (N, 2); A (N, 2, 2) -> (N,) float32."""
    if len(pts) == 0:
        return np.zeros(0, np.float32)
    xy = pts[:, None, :].astype(np.float32) + offsets[None] @ A.astype(np.float32).transpose(0, 2, 1)
    I = _sample(grey.astype(np.float32, copy=False), xy)
    Ic = I - I.mean(1, keepdims=True)
    Tc = templates - templates.mean(1, keepdims=True)
    return ((Ic * Tc).sum(1) / np.sqrt((Ic ** 2).sum(1) * (Tc ** 2).sum(1) + 1e-6)).astype(np.float32)

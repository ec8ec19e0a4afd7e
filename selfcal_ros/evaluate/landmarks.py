"""Depth on real frames without a depth sensor: against the landmarks the window bundle triangulates.

Real frames here have no ground-truth depth, but their geometry is known well enough: the window bundle
(core/calib) tracks corners across the clip and solves poses and landmarks with K held at the true calibration.
Its depth prior is off by default (`WindowConfig.depth_prior_rel` 0), so those landmarks come from the tracks
alone, up to one global scale; the depth net under test never enters them. Each solved keyframe's landmark
z-depths are the sparse reference for the net's depth map, with per-image median scaling as in the Eigen protocol.

Limit: a vehicle driving ahead in the camera's own direction moves along the epipolar lines, so its corners pass
the epipolar test and triangulate as a static point at a wrong (farther) depth; a net that sees the vehicle where
it is then scores worse. Dense traffic (the shared KITTI frames) makes the reference favour far depths.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import cv2
import numpy as np
import torch

from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.evaluate.metrics import depth_errors



@dataclass
class SparseDepth:
    """One solved keyframe: frame index, uv (N, 2) image pixels, z (N,) landmark z-depth (one global scale), ids (N,)
    track ids."""
    frame: int
    uv: np.ndarray
    z: np.ndarray
    ids: np.ndarray


def landmark_depths(images: Sequence[np.ndarray], camera: PinholeCamera, stamps: Sequence[float] | None = None,
                    rounds_every: int = 3, min_parallax_deg: float = 3.0, init_depth: float = 15.0
                    ) -> list[SparseDepth]:
    """(H, W, 3) uint8 RGB frames of one clip, with K held at `camera` (image size) -> the window bundle's
    landmarks in every solved keyframe (every frame is a keyframe; the estimator's held-out ones get no pose).
    Rounds run every `rounds_every` frames, as the node would, so that the bundle grows the way it does online.
    Only landmarks whose rays meet at `min_parallax_deg` or more are kept: a point seen under less has a depth the
    tracks hardly constrain (measured on the shared KITTI frames: such points ran to 100x the median range).
    init_depth: the constant depth handed to the bundle in place of a net's (where new points start, and the
    global scale); the landmarks' shape does not depend on it."""
    from selfcal_ros.core.calib.window_estimator import WindowEstimator
    from selfcal_ros.core.keyframes import Keyframe

    def depth_fn(x: torch.Tensor) -> torch.Tensor:     # (B, 3, h, w) -> (B, 1, h, w), no net
        return torch.full((len(x), 1, x.shape[2], x.shape[3]), init_depth)

    est = WindowEstimator(window=max(len(images), 3))
    for i, im in enumerate(images):
        net = torch.from_numpy(cv2.resize(im, (320, 96), interpolation=cv2.INTER_AREA)).permute(2, 0, 1).float()
        t = float(stamps[i]) if stamps is not None else 0.1 * i
        est.push(Keyframe(i, t, net / 255, grey=cv2.cvtColor(im, cv2.COLOR_RGB2GRAY)))
        if (i >= 5 and i % rounds_every == 2) or i == len(images) - 1:
            est.run_round(camera, depth_fn, free=())
    bundle = est.bundle
    if bundle is None:
        return []
    sharp = _well_triangulated(est.tracker.frames, bundle.poses, bundle.points, min_parallax_deg)
    out = []
    for f in est.tracker.frames:
        T = bundle.poses.get(f.kf)
        if T is None:
            continue
        keep = [j for j, tid in enumerate(f.ids) if int(tid) in sharp]
        if not keep:
            continue
        X = np.stack([bundle.points[int(f.ids[j])] for j in keep])           # (N, 3) world
        z = ((X - T[:3, 3]) @ T[:3, :3])[:, 2]                               # camera-frame z = R^T (X - t)
        good = z > 0
        out.append(SparseDepth(f.kf, f.pts[keep][good].astype(np.float64), z[good], f.ids[keep][good]))
    return out


def _well_triangulated(frames, poses: dict[int, np.ndarray], points: dict[int, np.ndarray],
                       min_parallax_deg: float) -> set[int]:
    """Track ids whose landmark is seen from camera centres at least `min_parallax_deg` apart (the widest pair)."""
    centres: dict[int, list[np.ndarray]] = {}
    for f in frames:
        T = poses.get(f.kf)
        if T is None:
            continue
        for tid in f.ids.tolist():
            if tid in points:
                centres.setdefault(tid, []).append(T[:3, 3])
    cos_min = np.cos(np.radians(min_parallax_deg))
    out = set()
    for tid, cs in centres.items():
        if len(cs) < 2:
            continue
        rays = points[tid] - np.stack(cs)
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        if float((rays @ rays.T).min()) <= cos_min:
            out.add(tid)
    return out


def sparse_depth_metrics(depth_of: Callable[[int], np.ndarray], refs: Sequence[SparseDepth],
                         size: tuple[int, int], min_points: int = 20) -> dict[str, float]:
    """depth_of(frame) -> (h, w) predicted depth at any size; refs from `landmark_depths` at image `size` (W, H).
    -> the standard errors, averaged over keyframes with at least `min_points` landmarks, after scaling each
    prediction by the median ratio (its landmarks' z over its depth there), plus "images" and "points"."""
    W, H = size
    rows, points = [], 0
    for ref in refs:
        if len(ref.z) < min_points:
            continue
        d = np.asarray(depth_of(ref.frame), np.float64)
        h, w = d.shape
        u = np.clip(np.round((ref.uv[:, 0] + 0.5) * w / W - 0.5).astype(int), 0, w - 1)
        v = np.clip(np.round((ref.uv[:, 1] + 0.5) * h / H - 0.5).astype(int), 0, h - 1)
        pred = d[v, u]
        pred = pred * np.median(ref.z) / np.median(pred)
        rows.append(depth_errors(ref.z, pred))
        points += len(ref.z)
    if not rows:
        return {"images": 0, "points": 0}
    mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    return {**mean, "images": len(rows), "points": points}

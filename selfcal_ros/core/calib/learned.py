"""The learned path's geometric terms: the window's tracked corners and poses turned into losses on the nets.

Online, a round of the window estimator is followed by `learn_steps` gradient steps of the IntrinsicNet and
the pose decoder (core/calib/learning.py, `OnlineLearning.round`). Their loss is Monodepth2's photometric loss plus two terms
built here from the geometric front end:
- a corner reprojection term: each tracked corner of the target keyframe, lifted with the frozen depth net's depth
  and the IntrinsicNet's K, moved by the pose net's motion and projected with the same K, against where the
  tracker found it in the source keyframe (a robust, Huber, error in net pixels);
- a weak pull of the pose net's rotations toward the window bundle's (rotation only: the bundle's translation has
  its own scale).
Also here: how sure the learned focal is (`learned_sigma`), and the disagreement test against the geometric K.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from selfcal_ros.core.calib.tracks import FrameTracks, WindowTracker
from selfcal_ros.core.cameras.pinhole import PinholeCamera


@dataclass(frozen=True)
class Corners:
    """One target keyframe's corners seen again in a source keyframe, at the net size.

    cur (N, 2) and src (N, 2) net pixels; depth (N,) frozen depth-net z-depth at `cur`."""
    cur: torch.Tensor
    src: torch.Tensor
    depth: torch.Tensor


@dataclass(frozen=True)
class LearnedEstimate:
    """The learned path's state after a round: its K (image size), how sure it is, what it cost."""
    camera: PinholeCamera
    sigma_rel: float            # 1-sigma of the focal, relative to it (learned_sigma)
    settled: bool               # the focal stopped moving (learned_sigma): the disagreement test applies
    steps: int                  # network steps since the last reset
    loss_first: float           # the round's first and last training loss
    loss_last: float


def to_net_px(pts: np.ndarray, track_size: tuple[int, int], net_size: tuple[int, int]) -> np.ndarray:
    """(N, 2) pixels at the tracking size (h, w) -> the net size (w, h), pixel centres kept (cv2.resize's map)."""
    (th, tw), (nw, nh) = track_size, net_size
    return np.stack([(pts[:, 0] + 0.5) * nw / tw - 0.5, (pts[:, 1] + 0.5) * nh / th - 0.5], 1)


def _frame(tracker: WindowTracker, kf: int) -> FrameTracks | None:
    for f in tracker.frames:
        if f.kf == kf:
            return f
    return None


def triplet_corners(tracker: WindowTracker, kfs: tuple[int, int, int], depth: torch.Tensor,
                    track_size: tuple[int, int], min_corners: int = 8) -> tuple[Corners, Corners] | None:
    """The corners of keyframe kfs[1] tracked into kfs[0] and kfs[2] (tracks that failed an epipolar test left
    out) -> (to prev, to next), or None when either pair has fewer than `min_corners`.

    depth (1, h, w): the target's frozen net-size depth."""
    cur = _frame(tracker, kfs[1])
    if cur is None:
        return None
    _, h, w = depth.shape
    out = []
    for kf in (kfs[0], kfs[2]):
        src = _frame(tracker, kf)
        if src is None:
            return None
        ids, ia, ib = np.intersect1d(cur.ids, src.ids, return_indices=True)
        keep = ~np.isin(ids, np.fromiter(tracker.rejected, np.int64, len(tracker.rejected)))
        if keep.sum() < min_corners:
            return None
        pc = to_net_px(cur.pts[ia[keep]].astype(np.float64), track_size, (w, h))
        ps = to_net_px(src.pts[ib[keep]].astype(np.float64), track_size, (w, h))
        pc_t = torch.from_numpy(pc).float().to(depth.device)
        # bilinear depth at the corners (align_corners=False: grid -1..1 spans the pixel edges)
        grid = torch.stack([(pc_t[:, 0] + 0.5) / w * 2 - 1, (pc_t[:, 1] + 0.5) / h * 2 - 1], 1)
        z = F.grid_sample(depth[None].float(), grid[None, None], align_corners=False)[0, 0, 0]
        ok = torch.isfinite(z) & (z > 0)
        if int(ok.sum()) < min_corners:
            return None
        out.append(Corners(pc_t[ok], torch.from_numpy(ps).float().to(depth.device)[ok], z[ok]))
    return out[0], out[1]


def corner_reprojection(corners: Corners, T_src_cur: torch.Tensor, K: torch.Tensor, huber_px: float = 1.0
                        ) -> torch.Tensor:
    """Mean Huber reprojection error (net px) of the target's corners in the source.

    T_src_cur (4, 4) from the pose net, K (3, 3) the IntrinsicNet's; both differentiable."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    x = (corners.cur[:, 0] - cx) / fx * corners.depth
    y = (corners.cur[:, 1] - cy) / fy * corners.depth
    X = torch.stack([x, y, corners.depth], 1) @ T_src_cur[:3, :3].T + T_src_cur[:3, 3]
    z = X[:, 2].clamp(min=1e-3)
    proj = torch.stack([fx * X[:, 0] / z + cx, fy * X[:, 1] / z + cy], 1)
    return F.huber_loss(proj, corners.src, delta=huber_px, reduction="mean")


def bundle_rotations(poses: dict[int, np.ndarray], kfs: tuple[int, int, int]) -> torch.Tensor | None:
    """The window bundle's motion of a triplet as the pose net states it: (2, 3) axis-angle of T_cur_prev and
    T_next_cur, or None when the bundle holds no pose for one of the keyframes. poses: kf -> T_world_cam."""
    if any(k not in poses for k in kfs):
        return None
    R = [poses[k][:3, :3] for k in kfs]
    rows = [cv2.Rodrigues(R[1].T @ R[0])[0].reshape(3), cv2.Rodrigues(R[2].T @ R[1])[0].reshape(3)]
    return torch.from_numpy(np.stack(rows)).float()


def learned_sigma(history: list[float], floor: float, settle: float) -> tuple[float, bool]:
    """The learned focal's 1-sigma relative to it, and whether it has settled, from its value after each of the
    recent rounds (oldest first).

    Why not a covariance: the photometric loss is no likelihood with a known noise, and the learned focal is biased
    by the depth and pose nets as much as it is noisy; `floor` is the accuracy the learned path is trusted to
    (its measured error). Settled: at least 3 rounds, the last 3 within `settle` (relative) of each other. Why:
    Adam's steps have a fixed size, so a focal whose steps agree in sign moves at ~1-2.4 % a round wherever the
    loss's minimum is, and where it stands then says only which way the gradient points (measured, corner seed 6
    from -10 %: ~1 % a round to +13 % while the window's candidate stayed within +1.0..+1.5 %). Before 3 rounds the
    sigma is infinite."""
    if len(history) < 3:
        return math.inf, False
    recent = np.asarray(history[-3:])
    rel = np.asarray(history) / history[-1]
    spread = float(np.std(rel))
    return max(floor, spread), bool(np.ptp(recent) / abs(history[-1]) <= settle)


def disagreement(learned: float, sigma_learned: float, published: float, geometric: float, sigma_geometric: float
                 ) -> float:
    """How many combined 1-sigmas the learned focal lies outside the span from the published focal to the
    geometric one (0 inside it). Focals in px at one image size; sigmas relative.

    Why a span and not a distance: the learned path starts at the published K and moves by gradient steps, so it
    lags a solver by many rounds (measured, turns seed 0, 15 % off: the window's focal was within 1 % at round 6,
    the learned one at +8 % until round 16 and within 1 % by round 27). A learned focal between the two is on its
    way; one beyond either end contradicts the geometric move."""
    sigma = math.hypot(sigma_learned, sigma_geometric) * abs(geometric)
    lo, hi = min(published, geometric), max(published, geometric)
    outside = max(lo - learned, learned - hi, 0.0)
    return outside / sigma if sigma > 0 else (math.inf if outside > 0 else 0.0)

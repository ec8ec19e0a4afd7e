"""A second bundle pass each round without the loosely fitting tracks (a screen of issue 15's robust loss).

`install(cut)` wraps WindowBundle.solve: after the round's solve, the tracks whose worst reprojection residual lies
above `cut` px (and at most outlier_px, which the solve itself rejects for good) are left out of a second solve,
warm-started at the first. They are left out through `tracker.rejected` for that call only, and are back for the
next round: a round whose K is still wrong misfits good tracks too, and a permanent cut that tight made the track
set, and so the K, depend on the start (bench/NOTES.md, session 26). The package is unchanged.
"""
from __future__ import annotations

import numpy as np

from selfcal_ros.core.calib.window_ba import WindowBundle


def worst_residuals(bundle: WindowBundle, obs: dict[int, list[tuple[int, np.ndarray]]], frames_kf: list[int]
                    ) -> dict[int, float]:
    """track -> its worst reprojection residual at the bundle's poses, points and K, px (inf behind a camera)."""
    K = bundle.camera.K
    worst: dict[int, float] = {}
    for tid, lst in obs.items():
        x = bundle.points[tid]
        T = np.array([bundle.poses[frames_kf[fi]] for fi, _ in lst])            # (n, 4, 4) T_world_cam
        pc = np.einsum("nji,nj->ni", T[:, :3, :3], x - T[:, :3, 3])             # R^T (x - t)
        seen = np.array([p for _, p in lst], np.float64)
        if np.any(pc[:, 2] <= 1e-6):
            worst[tid] = np.inf
            continue
        worst[tid] = float(np.linalg.norm(bundle.kind.project(pc, K) - seen, axis=1).max())
    return worst


def install(cut: float) -> None:
    """Make every WindowBundle solve twice a round, the second time without the tracks above `cut` px."""
    one_pass = WindowBundle.solve

    def solve(self: WindowBundle, tracker, depth_at, train_kf, free=None):
        first = one_pass(self, tracker, depth_at, train_kf, free)
        if not first.ok:
            return first
        frames_kf = [f.kf for f in tracker.frames]
        obs = {t: lst for t, lst in tracker.observations(train_kf, self.config.min_obs).items()
               if t in self.points and all(frames_kf[fi] in self.poses for fi, _ in lst)}
        loose = {t for t, v in worst_residuals(self, obs, frames_kf).items() if cut < v <= self.config.outlier_px}
        if not loose or len(obs) - len(loose) < 20:
            return first
        tracker.rejected.update(loose)
        try:
            return one_pass(self, tracker, depth_at, train_kf, free)
        finally:
            tracker.rejected.difference_update(loose)

    WindowBundle.solve = solve

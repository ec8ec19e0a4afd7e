"""Sliding-window bundle adjustment on GTSAM: keyframe poses, landmarks and ONE shared pinhole calibration.

Each round re-solves the window the tracker holds (its newest `window` keyframes), warm-started from the previous
round's poses, points and K, with GTSAM's Levenberg-Marquardt:
- GeneralSFMFactor2Cal3_S2 per observation (pose, landmark, calibration), Huber-robust at `huber_px`;
- the gauge: the window's first training pose is held by a tight prior; the scale comes from weak priors that put
  each landmark near the learned depth of its first observation (sigma `depth_prior_rel` x depth);
- skew held at 0 by a prior; with the aspect tie, fy = aspect x fx by a stiff custom factor (one focal);
- the calibration's marginal covariance, scaled by the a-posteriori variance factor, is the round's 1-sigma.
New keyframes start from RANSAC PnP on the landmarks already placed (the learned depth gives them a metric
start), new landmarks from the learned depth at their first observation. Keyframes and tracks that leave the
window are dropped (a bounded window, so the work per keyframe is bounded). `held_out_cost` is the gate's
geometric A/B: the held-out keyframes' poses and landmarks re-fitted with K fixed at a given camera.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import cv2
import gtsam
import numpy as np
from gtsam.symbol_shorthand import K as KEY_K, L, X

from selfcal_ros.core.calib.tracks import WindowTracker
from selfcal_ros.core.camera import PinholeCamera

DepthAt = Callable[[int, np.ndarray], np.ndarray]   # (keyframe, (N, 2) tracking pixels) -> (N,) depth, NaN unknown
PARAMS = ("fx", "fy", "cx", "cy")


@dataclass(frozen=True)
class WindowConfig:
    huber_px: float = 1.0
    iterations: int = 20
    ab_iterations: int = 20
    depth_prior_rel: float = 0.5     # landmark prior sigma relative to its learned depth (weak: scale, not shape)
    min_obs: int = 3                 # observations of a landmark in the solved keyframes
    outlier_px: float = 4.0          # a track with a residual above this after a solve is rejected
    aspect_tie: bool = True
    default_depth_m: float = 10.0    # a landmark whose learned depth is unusable starts here (no depth prior)


@dataclass
class WindowResult:
    camera: PinholeCamera            # at the tracking size
    sigma: dict[str, float]          # 1-sigma per parameter, tracking pixels
    rotation_range_deg: dict[str, float]   # "yaw", "pitch", "roll": range of the window's orientation
    rotation_rate_deg: dict[str, float]    # mean |per-keyframe rotation| about each axis
    keyframes: int
    landmarks: int
    observations: int
    rms_px: float
    variance_factor: float
    ok: bool = True
    reason: str = ""


def _cal(cam: PinholeCamera) -> gtsam.Cal3_S2:
    return gtsam.Cal3_S2(cam.fx, cam.fy, 0.0, cam.cx, cam.cy)


def _camera(cal: gtsam.Cal3_S2, width: int, height: int) -> PinholeCamera:
    return PinholeCamera(width, height, cal.fx(), cal.fy(), cal.px(), cal.py())


def _aspect_factor(aspect: float, sigma: float) -> gtsam.CustomFactor:
    """fx - aspect * fy = 0 on the calibration (tangent order fx, fy, s, u0, v0): the pixel aspect does not drift."""
    def err(_f: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> np.ndarray:
        c = v.atCal3_S2(KEY_K(0))
        if H is not None:
            H[0] = np.array([[1.0, -aspect, 0.0, 0.0, 0.0]])
        return np.array([c.fx() - aspect * c.fy()])
    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, sigma), [KEY_K(0)], err)


def rotation_stats(poses: list[np.ndarray]) -> tuple[dict[str, float], dict[str, float]]:
    """poses: T_world_cam (4, 4) in time order -> (range, mean |rate|) in degrees about the camera axes
    (x: pitch, y: yaw, z: roll) of the orientation relative to the first keyframe."""
    if len(poses) < 2:
        zero = {"pitch": 0.0, "yaw": 0.0, "roll": 0.0}
        return dict(zero), dict(zero)
    R0 = poses[0][:3, :3]
    rel = np.array([cv2.Rodrigues(R0.T @ p[:3, :3])[0].reshape(3) for p in poses])
    steps = np.array([cv2.Rodrigues(a[:3, :3].T @ b[:3, :3])[0].reshape(3) for a, b in zip(poses, poses[1:])])
    rng = np.degrees(rel.max(0) - rel.min(0))
    rate = np.degrees(np.abs(steps).mean(0))
    names = ("pitch", "yaw", "roll")
    return dict(zip(names, map(float, rng))), dict(zip(names, map(float, rate)))


@dataclass
class WindowBundle:
    """The window's state between rounds: poses (keyframe -> T_world_cam (4, 4)), points (track -> (3,) world),
    the first-observation depth prior of each point, and the calibration at the tracking size."""
    camera: PinholeCamera
    config: WindowConfig = field(default_factory=WindowConfig)
    poses: dict[int, np.ndarray] = field(default_factory=dict)
    points: dict[int, np.ndarray] = field(default_factory=dict)
    priors: dict[int, tuple[int, float]] = field(default_factory=dict)   # track -> (keyframe, learned z-depth)

    def reset(self, camera: PinholeCamera | None = None) -> None:
        if camera is not None:
            self.camera = camera
        self.poses.clear()
        self.points.clear()
        self.priors.clear()

    # -- initialisation of what the window has not seen yet ---------------------------------------------------
    def _place(self, tracker: WindowTracker, depth_at: DepthAt) -> None:
        """Poses for new keyframes (PnP on placed landmarks), points for new tracks (learned depth)."""
        K = self.camera.K
        Kinv = np.linalg.inv(K)
        alive_kf = {f.kf for f in tracker.frames}
        alive_ids = {int(i) for f in tracker.frames for i in f.ids}
        for kf in [k for k in self.poses if k not in alive_kf]:
            del self.poses[kf]
        for tid in [t for t in self.points if t not in alive_ids or t in tracker.rejected]:
            self.points.pop(tid, None)
            self.priors.pop(tid, None)
        last = None
        for f in tracker.frames:
            if f.kf not in self.poses:
                self.poses[f.kf] = self._pnp(f.ids, f.pts, K) if last is not None else np.eye(4)
                if self.poses[f.kf] is None:
                    self.poses[f.kf] = last.copy()
            last = self.poses[f.kf]
            new = [j for j, t in enumerate(f.ids.tolist()) if t not in self.points and t not in tracker.rejected]
            if not new:
                continue
            pts = f.pts[new].astype(np.float64)
            d = np.asarray(depth_at(f.kf, pts), np.float64)
            good = np.isfinite(d) & (d > 0.1) & (d < 500.0)
            d_use = np.where(good, d, self.config.default_depth_m)
            rays = (Kinv @ np.c_[pts, np.ones(len(pts))].T).T
            T = self.poses[f.kf]
            Xw = (T[:3, :3] @ (rays * d_use[:, None]).T).T + T[:3, 3]
            for tid, x, g, dd in zip(f.ids[new].tolist(), Xw, good, d_use):
                self.points[tid] = x
                if g:
                    self.priors[tid] = (f.kf, float(dd))

    def _pnp(self, ids: np.ndarray, pts: np.ndarray, K: np.ndarray, min_inliers: int = 12) -> np.ndarray | None:
        """T_world_cam from RANSAC PnP on the placed landmarks seen at these tracking pixels, or None."""
        sel = [j for j, t in enumerate(ids.tolist()) if t in self.points]
        if len(sel) < min_inliers:
            return None
        obj = np.array([self.points[int(ids[j])] for j in sel], np.float64)
        img = pts[sel].astype(np.float64)
        ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, None, iterationsCount=200, reprojectionError=2.0,
                                                 confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
        if not ok or inl is None or len(inl) < min_inliers:
            return None
        inl = inl.reshape(-1)
        ok, rvec, tvec = cv2.solvePnP(obj[inl], img[inl], K, None, rvec, tvec, True, cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            return None
        R = cv2.Rodrigues(rvec)[0]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R.T, -R.T @ tvec.reshape(3)
        return T

    def _depth_prior(self, tid: int) -> np.ndarray | None:
        """Where the learned depth puts landmark `tid`: on the ray from its first camera through the point's
        current estimate, at the learned z-depth. Why along the current ray: a prior at the first placement
        would also pull the point sideways, toward where the start K put it, and bias K (measured on noiseless
        synthetic tracks: cx -1.9 px, cy +1.5 px with the placement prior; the ray prior leaves only the scale)."""
        kf, depth = self.priors.get(tid, (None, math.nan))
        T = self.poses.get(kf) if kf is not None else None
        if T is None:
            return None
        ray = T[:3, :3].T @ (self.points[tid] - T[:3, 3])
        if ray[2] <= 1e-6:
            return None
        return T[:3, :3] @ (ray * (depth / ray[2])) + T[:3, 3]

    def _in_front(self, obs: dict[int, list[tuple[int, np.ndarray]]], frames_kf: list[int]
                  ) -> dict[int, list[tuple[int, np.ndarray]]]:
        """The placed landmarks that are in front of every camera observing them (GTSAM's projection factors
        throw on a point behind a camera; such a track is an outlier or a poor start, left out of this solve)."""
        out = {}
        for tid, lst in obs.items():
            x = self.points.get(tid)
            if x is None:
                continue
            if all((self.poses[frames_kf[fi]][:3, :3].T @ (x - self.poses[frames_kf[fi]][:3, 3]))[2] > 0.05
                   for fi, _ in lst if frames_kf[fi] in self.poses):
                out[tid] = lst
        return out

    # -- the round's solve ---------------------------------------------------------------------------------
    def _graph(self, obs: dict[int, list[tuple[int, np.ndarray]]], frames_kf: list[int], K_free: bool,
               anchor: int, cal: gtsam.Cal3_S2) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, int]:
        cfg = self.config
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        robust = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345),
                                                gtsam.noiseModel.Isotropic.Sigma(2, cfg.huber_px / 1.345))
        used_kf: set[int] = set()
        n_obs = 0
        for tid, lst in obs.items():
            for fi, p in lst:
                kf = frames_kf[fi]
                if K_free:
                    graph.add(gtsam.GeneralSFMFactor2Cal3_S2(gtsam.Point2(*map(float, p)), robust, X(kf), L(tid),
                                                             KEY_K(0)))
                else:
                    graph.add(gtsam.GenericProjectionFactorCal3_S2(gtsam.Point2(*map(float, p)), robust, X(kf),
                                                                   L(tid), cal))
                used_kf.add(kf)
                n_obs += 1
            values.insert(L(tid), gtsam.Point3(*self.points[tid]))
            x0 = self._depth_prior(tid)
            if x0 is not None:
                graph.add(gtsam.PriorFactorPoint3(L(tid), gtsam.Point3(*x0), gtsam.noiseModel.Isotropic.Sigma(
                    3, cfg.depth_prior_rel * self.priors[tid][1])))
        for kf in used_kf:
            values.insert(X(kf), gtsam.Pose3(self.poses[kf]))
        if anchor in used_kf:
            graph.add(gtsam.PriorFactorPose3(X(anchor), gtsam.Pose3(self.poses[anchor]),
                                             gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
        if K_free:
            values.insert(KEY_K(0), cal)
            graph.add(gtsam.PriorFactorCal3_S2(KEY_K(0), cal, gtsam.noiseModel.Diagonal.Sigmas(
                np.array([1e4, 1e4, 1e-6, 1e4, 1e4]))))
            if cfg.aspect_tie:
                graph.add(_aspect_factor(cal.fx() / cal.fy(), 1e-3))
        return graph, values, n_obs

    def solve(self, tracker: WindowTracker, depth_at: DepthAt, train_kf: set[int], free: tuple[str, ...] = PARAMS
              ) -> WindowResult:
        """One round over the training keyframes of the window; K starts at self.camera (tracking size). Parameters
        not in `free` are held at their current values."""
        cfg = self.config
        w, h = self.camera.width, self.camera.height
        self._place(tracker, depth_at)
        frames_kf = [f.kf for f in tracker.frames]
        obs = self._in_front(tracker.observations(train_kf, cfg.min_obs), frames_kf)
        train_order = [k for k in frames_kf if k in train_kf]
        if len(train_order) < 3 or len(obs) < 20:
            return self._failed(f"too few tracks in the window ({len(obs)} landmarks seen {cfg.min_obs}+ times in "
                                f"{len(train_order)} keyframes)")
        cal0 = _cal(self.camera)
        graph, values, n_obs = self._graph(obs, frames_kf, True, train_order[0], cal0)
        held = [i for i, n in enumerate(("fx", "fy", "", "cx", "cy")) if n and n not in free]
        if held:
            sig = np.full(5, 1e6)
            sig[held] = 1e-6
            graph.add(gtsam.PriorFactorCal3_S2(KEY_K(0), cal0, gtsam.noiseModel.Diagonal.Sigmas(sig)))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(cfg.iterations)
        try:
            result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        except RuntimeError as e:    # an indeterminate system (degenerate window): hold
            return self._failed(f"bundle adjustment failed: {str(e).splitlines()[0][:120]}")
        cal = result.atCal3_S2(KEY_K(0))
        if not all(math.isfinite(v) for v in cal.vector()) or cal.fx() <= 0 or cal.fy() <= 0:
            return self._failed("bundle adjustment diverged (non-finite or negative focal length)")
        # Adopt the solution; reject the tracks that still do not fit (movers along their epipolar lines).
        for kf in train_order:
            if result.exists(X(kf)):
                self.poses[kf] = result.atPose3(X(kf)).matrix()
        rejected, sq, n = self._adopt_points(result, obs, frames_kf, cal)
        tracker.rejected.update(rejected)
        camera = _camera(cal, w, h)
        n_par = 6 * len(train_order) + 3 * len(obs) + (2 if cfg.aspect_tie else 3)
        dof = max(2 * n - n_par, 1)
        var = float(2.0 * graph.error(result) / dof)
        sigma = self._sigma(graph, result, var)
        rng, rate = rotation_stats([self.poses[k] for k in train_order])
        self.camera = camera
        return WindowResult(camera, sigma, rng, rate, len(train_order), len(obs), n, math.sqrt(sq / max(n, 1)), var)

    def _adopt_points(self, result: gtsam.Values, obs: dict[int, list[tuple[int, np.ndarray]]],
                      frames_kf: list[int], cal: gtsam.Cal3_S2) -> tuple[set[int], float, int]:
        """Points from the solve; -> (tracks with a residual above outlier_px, sum of squared inlier residuals
        in px^2, inlier observation count)."""
        K = np.array([[cal.fx(), 0, cal.px()], [0, cal.fy(), cal.py()], [0, 0, 1.0]])
        bad: set[int] = set()
        sq, n = 0.0, 0
        for tid, lst in obs.items():
            x = np.asarray(result.atPoint3(L(tid)))
            self.points[tid] = x
            res = []
            for fi, p in lst:
                T = self.poses[frames_kf[fi]]
                pc = T[:3, :3].T @ (x - T[:3, 3])
                if pc[2] <= 1e-6:
                    res.append(math.inf)
                    continue
                q = K @ (pc / pc[2])
                res.append(float(np.hypot(q[0] - p[0], q[1] - p[1])))
            if max(res) > self.config.outlier_px:
                bad.add(tid)
            else:
                sq += sum(r * r for r in res)
                n += len(res)
        return bad, sq, n

    def _sigma(self, graph: gtsam.NonlinearFactorGraph, result: gtsam.Values, var: float) -> dict[str, float]:
        """1-sigma of fx, fy, cx, cy (tracking px) from the marginal covariance x the variance factor; inf when the
        marginal cannot be computed (an indeterminate window)."""
        try:
            cov = gtsam.Marginals(graph, result).marginalCovariance(KEY_K(0)) * max(var, 1e-12)
        except RuntimeError:
            return {n: math.inf for n in PARAMS}
        d = np.sqrt(np.maximum(np.diag(cov), 0.0))
        return {"fx": float(d[0]), "fy": float(d[1]), "cx": float(d[3]), "cy": float(d[4])}

    def _failed(self, reason: str) -> WindowResult:
        z = {"pitch": 0.0, "yaw": 0.0, "roll": 0.0}
        return WindowResult(self.camera, {n: math.inf for n in PARAMS}, dict(z), dict(z), 0, 0, 0, math.nan,
                            math.nan, ok=False, reason=reason)

    # -- the gate's geometric A/B --------------------------------------------------------------------------
    def held_out_cost(self, tracker: WindowTracker, camera: PinholeCamera, held_kf: set[int]) -> float:
        """Robust reprojection cost per observation of the held-out keyframes with K fixed at `camera` (tracking
        size): their poses (PnP at that K) and the landmarks they see (>= 2 held-out observations) re-fitted by
        ab_iterations LM iterations. NaN when there is nothing to compare on."""
        cfg = self.config
        frames_kf = [f.kf for f in tracker.frames]
        obs = self._in_front(tracker.observations(held_kf, 2), frames_kf)
        order = [k for k in frames_kf if k in held_kf and k in self.poses]
        if len(order) < 2 or len(obs) < 10:
            return math.nan
        saved = {k: self.poses[k] for k in order}
        K = camera.K
        by_kf = {f.kf: f for f in tracker.frames}
        try:
            for k in order:                          # a pose that suits this K, from the same landmarks
                T = self._pnp(by_kf[k].ids, by_kf[k].pts, K)
                if T is not None:
                    self.poses[k] = T
            graph, values, n_obs = self._graph(obs, frames_kf, False, order[0], _cal(camera))
            params = gtsam.LevenbergMarquardtParams()
            params.setMaxIterations(cfg.ab_iterations)
            result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
            cost = float(graph.error(result)) / max(n_obs, 1)
        except RuntimeError:
            return math.nan
        finally:
            self.poses.update(saved)
        return cost

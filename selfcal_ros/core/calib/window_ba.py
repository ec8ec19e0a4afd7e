"""Sliding-window bundle adjustment on GTSAM: keyframe poses, landmarks and ONE shared pinhole calibration.

Each round re-solves the window the tracker holds (its newest `window` keyframes), warm-started from the previous
round's poses, points and K, with GTSAM's Levenberg-Marquardt:
- GeneralSFMFactor2Cal3_S2 per observation (pose, landmark, calibration), Huber-robust at `huber_px`
  (Cal3DS2 with the lens' D held, for raw frames through a plumb_bob lens: `CalKind`);
- the gauge: the window's first training pose is held by a tight prior, and the scale by one factor on its
  distance to the farthest keyframe (optionally, weak priors put each landmark near its learned depth instead);
- skew held at 0 by a prior; with the aspect tie, fy = aspect x fx by a stiff custom factor (one focal);
- the calibration's marginal covariance, scaled by the a-posteriori variance factor, is the round's 1-sigma.
New keyframes start from RANSAC PnP on the triangulated landmarks, else from the essential matrix with the
previous keyframe; tracks become landmarks once they have the parallax to be triangulated (depth-free: see
`_place`). Keyframes and tracks that leave the window are dropped (a bounded window, so the work per keyframe is
bounded). `held_out_cost` is the gate's geometric A/B, cross-validated: the training keyframes re-fitted with K
fixed at a given camera, and the held-out keyframes scored against that structure.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Callable

import cv2
import gtsam
import numpy as np
from gtsam.symbol_shorthand import K as KEY_K, L, X

from selfcal_ros.core.calib.quiet import silenced
from selfcal_ros.core.calib.tracks import FrameTracks, WindowTracker
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.cameras.distorted import LENS_PARAMS, LensDistortion, rim_radius

DepthAt = Callable[[int, np.ndarray], np.ndarray]   # (keyframe, (N, 2) tracking pixels) -> (N,) depth, NaN unknown
PARAMS = ("fx", "fy", "cx", "cy")


@dataclass(frozen=True)
class WindowConfig:
    huber_px: float = 1.0
    # 40 LM iterations and 20 calibration steps a round (were 20 and 6): the focal direction converges slowly (see
    # `_k_steps`), and a round that stops short leaves a start-dependent K. Measured, turns seed 21 at 1242x375 from
    # 0.85 / 0.9 / 1.1 / 1.2 x f (replays, learned path off): published fx spread 0.89 -> 0.48 %; synthetic turns
    # at 640x192, seeds 0-2 and 11-15 (window alone): the same to 0.05 % but for seed 1 (+0.07 -> +0.43 %).
    iterations: int = 40
    ab_iterations: int = 20
    # Calibration steps after the joint solve (see `_k_steps`): each a Gauss-Newton step of K from the full
    # system, then the poses and points re-fitted with K pinned (at most `k_inner_iterations`).
    k_steps: int = 20
    k_inner_iterations: int = 8
    k_steps_max_sigma: float = 0.05  # only when K's focal is known to this (relative 1-sigma); each step <= 3 sigma
    # Landmark prior sigma relative to its learned depth; 0 = none (the default: the scale is held by one distance
    # factor instead, so a depth net that is wrong on these roads cannot bend the geometry).
    depth_prior_rel: float = 0.0
    vague_prior_rel: float = 10.0    # without depth priors: each landmark's prior sigma relative to its range
    min_parallax_deg: float = 1.0    # a track is triangulated once its rays are this far apart
    min_pnp_inliers: int = 30        # a new keyframe's PnP start needs this many triangulated landmarks
    min_obs: int = 3                 # observations of a landmark in the solved keyframes
    outlier_px: float = 4.0          # a track with a residual above this after a solve is rejected
    aspect_tie: bool = True
    # A warm-started round whose variance factor exceeds this many times the last adopted round's is solved again
    # from scratch (poses, points and pair rotations placed anew at the round's start K); the fit with the lower
    # variance factor is kept. Why: keyframes placed round by round at a wrong focal carry its rotation error, and a
    # window that turns fast can settle into a basin far from the truth (measured: a synthetic corner with movers,
    # 1242x375, 24 frames, from 1.1 x f: the fourth round ran from fx +9.9 % to +19.6 % with a 0.53 % sigma and
    # its variance factor 0.019 -> 0.087; solved from scratch at the same start K: +1.6 %, variance 0.018).
    restart_variance_ratio: float = 2.0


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
    lens: LensDistortion | None = None       # the lens the solve ended at (refined k1, k2, or the held D)
    lens_cov: np.ndarray | None = None       # (2, 2) covariance of the refined (k1, k2), variance factor applied
    diverged: bool = False                   # not ok because the solve ran off (non-finite): nothing was adopted
    restarted: bool = False                  # a poor warm fit was replaced by a solve from scratch (see WindowConfig)


@dataclass(frozen=True)
class Cheirality:
    """Counts the observations whose landmark lies behind the camera that sees it.

    Why: GTSAM's GeneralSFMFactor2 (the calibration a variable) catches its CheiralityException and scores such
    an observation 0, with zero Jacobians. So LM can lower the cost by moving landmarks (or keyframes) until they
    sit behind the cameras that see them, and a window folds over: on the real KITTI frames, with K held at the
    truth, a round ended with every landmark behind the first seven keyframes."""
    kf: np.ndarray       # (M,) keyframe of each observation
    tid: np.ndarray      # (M,) its landmark

    @property
    def size(self) -> int:
        return len(self.kf)

    def __call__(self, values: gtsam.Values) -> int:
        kfs, ki = np.unique(self.kf, return_inverse=True)
        tids, ti = np.unique(self.tid, return_inverse=True)
        T = np.array([values.atPose3(X(int(k))).matrix() for k in kfs])          # (K, 4, 4) T_world_cam
        P = np.array([values.atPoint3(L(int(t))) for t in tids])                  # (N, 3)
        z = np.einsum("mi,mi->m", T[ki, :3, 2], P[ti] - T[ki, :3, 3])            # depth in the camera
        return int(np.count_nonzero(z <= 0.0))


def _optimize(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, iterations: int,
              pause: Callable[[], None] | None = None, behind: Cheirality | None = None) -> gtsam.Values:
    """GTSAM Levenberg-Marquardt, one iteration per call into C++, `pause()` before each. GTSAM holds the GIL
    inside a call (one iteration: 40-100 ms on a 60-keyframe window at 640x192), so a caller that must not starve
    another thread (the node's image ingest) yields there. Same stopping rule as optimize(): GTSAM's own check.

    behind: the region behind a camera is infeasible, and GTSAM does not see it (see Cheirality). An iteration
    that puts more observations behind their cameras than the start had (plus 0.1 %, at least 3) is undone and LM
    restarts there with 10x its damping, as for a step that raised the cost; after 6 such steps in a row it stops."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(iterations)
    # Damping scaled by the Hessian's diagonal, not lambda times the identity: the window mixes pixels, metres and
    # priors of 1e-4..1e-3 (anchor, skew, aspect), and with identity damping the Cholesky of a 98 deg corner at
    # 1242x375 was indeterminate below lambda 1e5, so LM ended each iteration without a step (exact tracks from
    # 0.9 x f stopped at fx -3.58 %; test_window's corner case).
    params.setDiagonalDamping(True)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    err = opt.error()
    limit = behind(values) + max(3, behind.size // 1000) if behind is not None else 0
    done, refused = 0, 0
    while done < iterations:
        if pause is not None:
            pause()
        last = gtsam.Values(opt.values()) if behind is not None else None
        opt.iterate()
        done += 1
        if behind is not None and behind(opt.values()) > limit:
            refused += 1
            if refused > 6:
                return last
            params.setlambdaInitial(min(opt.lambda_() * 10.0, 1e10))
            opt = gtsam.LevenbergMarquardtOptimizer(graph, last, params)
            continue
        refused = 0
        new = opt.error()
        if not math.isfinite(new) or gtsam.checkConvergence(params, err, new):
            break
        err = new
    return opt.values()


# How far past the image rim (at the start K) the stand-in of a k3 / rational lens is fitted. Why: a solve from a
# wrong focal places the tracks at other radii, where a fit that ends at the rim is extrapolated, and the
# correction held during the solve is then pixels off. Measured on exact tracks through KITTI's raw lens (turns
# seed 5, 640x192, from 1.15 x f, five solves): fitted to 1.05 x the rim, fx +22.0 / +12.9 / +8.9 / +6.8 / +5.0 %;
# to 1.5 x, capped at the fold (1.21), +4.4 / +1.4 / +0.40 / +0.10 / +0.02 %. The window alone, KLT tracks, 60
# frames: seeds 5 / 6 / 7 ended at +0.47 / +0.37 / -0.05 % and seed 22 at 1242x375 at -0.98 % (fitted to the rim:
# +8.7 % on seed 5).
LENS_FIT_MARGIN = 1.5


@dataclass(frozen=True)
class CalKind:
    """The calibration variable of the window: GTSAM's Cal3_S2 for an undistorted image, Cal3DS2 (fx, fy, s, u0,
    v0, k1, k2, p1, p2: OpenCV's plumb_bob without k3) for a raw image through a lens, with its D held by a prior,
    or with k1 and k2 free (`refine`); a k3 or a rational_polynomial lens adds a `correction` to Cal3DS2. The
    tracks stay raw pixels and the lens is inside every projection, so K and D are solved as one camera (an
    undistortion at a guessed K converged at ~5 % a round from 15 % off, measured on synthetic turns)."""
    lens: LensDistortion | None = None
    refine: bool = False
    r_max: float = 1.2      # normalised radius out to which the stand-in of a k3 / rational lens is fitted

    @classmethod
    def fitted(cls, lens: LensDistortion | None, refine: bool, start: PinholeCamera) -> CalKind:
        """The kind for a solve from `start`: a k3 / rational lens' stand-in fitted out to LENS_FIT_MARGIN x the
        rim radius at the start's K, at most to where the lens folds over (LensDistortion.fold_radius)."""
        if lens is None:
            return cls(None, refine)
        # the fold first: past it the rim's undistortion does not converge (NaN), and min keeps its first argument
        return cls(lens, refine, min(lens.fold_radius(), LENS_FIT_MARGIN * rim_radius(start, lens)))

    @property
    def stand_in(self) -> LensDistortion | None:
        """The (k1, k2, p1, p2) lens Cal3DS2 holds: the lens itself, or the two-term fit of a k3 / rational one."""
        return self.lens if self.exact else _two_term(self.lens, self.r_max)

    @property
    def exact(self) -> bool:
        """Cal3DS2 holds the whole lens (plumb_bob without k3). Otherwise (k3, rational_polynomial) the rest of
        the lens is a per-observation correction: see `correction`."""
        return self.lens is None or (self.lens.model == "plumb_bob" and self.lens.coeffs[4] == 0.0)

    def correction(self, pc: np.ndarray, K: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points -> (N, 2) px that the full lens adds to Cal3DS2's (k1, k2, p1, p2) part, at K.

        Subtracted from the observations, it lets Cal3DS2 (with the two-term stand-in) represent any lens OpenCV
        projects. It is computed at the solve's start (poses, points, K) and held during the solve; each round
        renews it, and the rounds converge to the full model's fixed point. Why a fitted stand-in, not the lens'
        own k1, k2: KITTI's k3 -0.068 alone moves the rim ~12 px, and a correction that large, held while K moves,
        ran the focal away (exact tracks: +15 % -> +16.7 % in 4 rounds); the fit's remainder is ~1 px."""
        if self.exact or len(pc) == 0:
            return np.zeros((len(pc), 2))
        return self.lens.project(pc, K) - self.stand_in.project(pc, K)

    @property
    def dim(self) -> int:
        return 5 if self.lens is None else 9

    @property
    def names(self) -> tuple[str, ...]:
        """The estimated parameters in the tangent order after (fx, fy, s, u0, v0)."""
        return LENS_PARAMS if self.refine and self.lens is not None else ()

    def make(self, cam: PinholeCamera):
        if self.lens is None:
            return gtsam.Cal3_S2(cam.fx, cam.fy, 0.0, cam.cx, cam.cy)
        k1, k2, p1, p2 = self.stand_in.coeffs[:4]
        return gtsam.Cal3DS2(cam.fx, cam.fy, 0.0, cam.cx, cam.cy, k1, k2, p1, p2)

    def at(self, values: gtsam.Values):
        return values.atCal3_S2(KEY_K(0)) if self.lens is None else values.atCal3DS2(KEY_K(0))

    def with_cal(self, cal) -> CalKind:
        """The lens a solve ended at (k1, k2 from the Cal3DS2 when refined; otherwise this kind unchanged)."""
        if not self.names:
            return self
        # the stand-in's k1, k2 are the lens' own plus what k3 adds over the rim (linear in k3 for plumb_bob)
        off = np.subtract(self.stand_in.coeffs[:2], self.lens.coeffs[:2])
        return CalKind(self.lens.with_radial(cal.k1() - off[0], cal.k2() - off[1]), True, self.r_max)

    def sfm_factor(self, *a):
        return (gtsam.GeneralSFMFactor2Cal3_S2 if self.lens is None else gtsam.GeneralSFMFactor2Cal3DS2)(*a)

    def projection_factor(self, *a):
        return (gtsam.GenericProjectionFactorCal3_S2 if self.lens is None else
                gtsam.GenericProjectionFactorCal3DS2)(*a)

    def prior(self, cal, sigmas5: np.ndarray, radial: float | None = None):
        """A prior on the calibration: these sigmas on (fx, fy, s, u0, v0); on D 1e-6 (held), except k1, k2 at
        `radial` when refined (default 1: a unit prior that only keeps the system definite)."""
        sig = np.r_[sigmas5, np.full(self.dim - 5, 1e-6)]
        if self.names:
            sig[5:7] = 1.0 if radial is None else radial
        return (gtsam.PriorFactorCal3_S2 if self.lens is None else gtsam.PriorFactorCal3DS2)(
            KEY_K(0), cal, gtsam.noiseModel.Diagonal.Sigmas(sig))

    def project(self, pc: np.ndarray, K: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points (z > 0) -> (N, 2) image pixels (raw, through the lens)."""
        if self.lens is None:
            q = (K @ pc.T).T
            return q[:, :2] / q[:, 2:3]
        return self.lens.project(pc, K)

    def undistort(self, pts: np.ndarray, K: np.ndarray) -> np.ndarray:
        return pts if self.lens is None else self.lens.undistort(pts, K).astype(np.float32)

    @property
    def cv_d(self) -> np.ndarray | None:
        return None if self.lens is None else self.lens.cv


@lru_cache(maxsize=64)
def _two_term(lens: LensDistortion, r_max: float) -> LensDistortion:
    return lens.two_term(r_max)


def _camera(cal, width: int, height: int) -> PinholeCamera:
    return PinholeCamera(width, height, cal.fx(), cal.fy(), cal.px(), cal.py())


def _aspect_factor(aspect: float, sigma: float, kind: CalKind) -> gtsam.CustomFactor:
    """fx - aspect * fy = 0 on the calibration (tangent order fx, fy, s, u0, v0[, k1, k2, p1, p2]): the pixel
    aspect does not drift."""
    def err(_f: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> np.ndarray:
        c = kind.at(v)
        if H is not None:
            H[0] = np.r_[1.0, -aspect, np.zeros(kind.dim - 2)].reshape(1, -1)
        return np.array([c.fx() - aspect * c.fy()])
    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, sigma), [KEY_K(0)], err)


def _distance_factor(other: int, origin: np.ndarray, length: float, sigma: float) -> gtsam.CustomFactor:
    """|t_other - origin| = length: the window's scale gauge (the anchor pose, at `origin`, is held by a prior).
    Pose3's tangent is (rotation, body-frame translation), so d t / d xi_t = R."""
    def err(_f: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> np.ndarray:
        pose = v.atPose3(X(other))
        diff = np.asarray(pose.translation()) - origin
        n = float(np.linalg.norm(diff))
        if H is not None:
            H[0] = np.r_[np.zeros(3), (diff / max(n, 1e-12)) @ pose.rotation().matrix()].reshape(1, 6)
        return np.array([n - length])
    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, sigma), [X(other)], err)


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


def _ray_rotation(pa: np.ndarray, pb: np.ndarray, K: np.ndarray) -> np.ndarray:
    """R_b_a (3, 3): the rotation that best maps the rays of pixels pa (N, 2) onto those of pb (N, 2) (Kabsch,
    twice, the second time without rays more than 3x the median angle off)."""
    Kinv = np.linalg.inv(K)
    ra = (Kinv @ np.c_[pa, np.ones(len(pa))].T).T
    rb = (Kinv @ np.c_[pb, np.ones(len(pb))].T).T
    ra /= np.linalg.norm(ra, axis=1, keepdims=True)
    rb /= np.linalg.norm(rb, axis=1, keepdims=True)
    keep = np.ones(len(pa), bool)
    for _ in range(2):                    # rb = R ra, rays in the a and b camera frames
        U, _s, Vt = np.linalg.svd(ra[keep].T @ rb[keep])
        D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(Vt.T @ U.T)))])
        R = Vt.T @ D @ U.T
        err = np.linalg.norm(rb - ra @ R.T, axis=1)
        keep = err <= 3.0 * max(float(np.median(err)), 1e-9)
    return R


def _relative_motion(pa: np.ndarray, pb: np.ndarray, K: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(R_b_a (3, 3), unit t (3,), inlier mask (N,) bool) of two views from their shared pixels pa, pb (N, 2), from
    the essential matrix (RANSAC at 1 px, against movers), or None when the pair barely moved (median flow < 0.5 px)
    or fewer than 15 points pass recoverPose. (cv2.USAC_ACCURATE was tried: on synthetic turns and corners the
    window's K moved by at most 0.4 %, and rounds took up to twice as long; bench/NOTES.md, session 19.)"""
    if np.median(np.linalg.norm(pb - pa, axis=1)) < 0.5:
        return None
    E, inl = cv2.findEssentialMat(pa, pb, K, cv2.RANSAC, 0.999, 1.0)
    if E is None or E.shape != (3, 3):
        return None
    n, R, t, inl = cv2.recoverPose(E, pa, pb, K, mask=inl)
    if n < 15:
        return None
    return R, t.reshape(3), inl.reshape(-1) > 0


def _pair_rotation(pa: np.ndarray, pb: np.ndarray, K: np.ndarray) -> np.ndarray:
    """R_b_a (3, 3) of two views from their shared pixels pa, pb (N, 2): the essential matrix's, or the ray fit
    when the pair barely moved or the essential matrix is degenerate."""
    motion = _relative_motion(pa, pb, K)
    return motion[0] if motion is not None else _ray_rotation(pa, pb, K)


@dataclass
class WindowBundle:
    """The window's state between rounds: poses (keyframe -> T_world_cam (4, 4)), points (track -> (3,) world),
    the first-observation depth prior of each point, and the calibration at the tracking size."""
    camera: PinholeCamera
    config: WindowConfig = field(default_factory=WindowConfig)
    poses: dict[int, np.ndarray] = field(default_factory=dict)
    points: dict[int, np.ndarray] = field(default_factory=dict)
    priors: dict[int, tuple[int, float]] = field(default_factory=dict)   # track -> (keyframe, learned z-depth)
    pause: Callable[[], None] | None = None    # called between solver iterations: lets a busier thread run
    kind: CalKind = field(default_factory=CalKind)   # the lens of the raw tracks (held), none by default
    _behind: Cheirality | None = field(default=None, init=False, repr=False)   # the solve in progress
    # (keyframe a, keyframe b) -> (fx, R_b_a at that focal) of consecutive keyframes (see `_pair_orientations`)
    _pair_rot: dict[tuple[int, int], tuple[float, np.ndarray]] = field(default_factory=dict, init=False, repr=False)
    _last_var: float = field(default=math.nan, init=False, repr=False)   # variance factor of the last adopted solve

    def reset(self, camera: PinholeCamera | None = None) -> None:
        if camera is not None:
            self.camera = camera
        self.poses.clear()
        self.points.clear()
        self.priors.clear()
        self._pair_rot.clear()

    # -- initialisation of what the window has not seen yet ---------------------------------------------------
    def _place(self, tracker: WindowTracker, depth_at: DepthAt, train_kf: set[int]) -> None:
        """Poses for new keyframes, points for tracks that now have the parallax to be triangulated.

        Depth-free on purpose: a depth net that has never seen the vehicle's roads put PnP starts tens of degrees
        off on real KITTI frames (measured, session 4). A new keyframe's pose comes from RANSAC PnP on triangulated
        landmarks, else from the essential matrix with the previous keyframe (scaled by the previous step); the
        learned depth only sets the metric scale of the window's first pair. New landmarks come from keyframes that a
        solve has placed: a keyframe started this round lends its views from the next round on (see the comment
        below). Through a lens this runs on the tracks undistorted at the warm start's K (a start only: the solve
        itself projects through the lens)."""
        K = self.camera.K
        if self.kind.lens is not None:
            tracker = WindowTracker(tracker.config, tracker.window,
                                    [FrameTracks(f.kf, f.stamp, f.ids, self.kind.undistort(f.pts, K))
                                     for f in tracker.frames], tracker.rejected)
        alive_kf = {f.kf for f in tracker.frames}
        alive_ids = {int(i) for f in tracker.frames for i in f.ids}
        for kf in [k for k in self.poses if k not in alive_kf]:
            del self.poses[kf]
        for tid in [t for t in self.points if t not in alive_ids or t in tracker.rejected]:
            self.points.pop(tid, None)
            self.priors.pop(tid, None)
        solved = set(self.poses)
        prev = None
        for f in tracker.frames:
            if f.kf not in self.poses:
                T = None if prev is None else self._pnp(f.ids, f.pts, K, self.config.min_pnp_inliers)
                if T is None and prev is not None:
                    T = self._essential(prev, f, K, depth_at, tracker.rejected)
                if T is None and prev is not None:
                    T = self._rotation_step(prev, f, K, tracker.rejected)
                self.poses[f.kf] = T if T is not None else (np.eye(4) if prev is None else self.poses[prev.kf].copy())
            prev = f
        # New landmarks only from keyframes a solve has placed (all of them in the window's first round). Why: points
        # triangulated from a new keyframe's PnP start inherit its error, and the solve can settle into that error
        # instead of correcting it (measured: a synthetic corner with movers at 1242x375, seed 5: near points at
        # twice their depth held the new keyframe 0.8 deg off, and the calibration steps then walked fx 716 -> 804
        # px in one round, truth 721.5; with this, 703-713 px in every round).
        placed = train_kf & solved
        self._triangulate(tracker, depth_at, placed if len(placed) >= 2 else train_kf)
        self._pair_orientations(tracker, K)

    def _pair_orientations(self, tracker: WindowTracker, K: np.ndarray) -> None:
        """R_b_a of each consecutive keyframe pair of the window, from the pair's tracks alone (cached until the focal
        moves by 2 %). Why: the bundle's own orientations are not a measure of the rotation the window
        saw. On a straight road, forward motion leaves yaw trading with sideways translation (and the focal):
        on the shared real KITTI frames (a straight road; pairwise essential matrices at the true K chain to
        < 0.6 deg) the bundle's yaw ranged over 3.6-6.5 deg, which freed K for the learned path."""
        alive = {f.kf for f in tracker.frames}
        for key in [k for k in self._pair_rot if k[0] not in alive or k[1] not in alive]:
            del self._pair_rot[key]
        for a, b in zip(tracker.frames, tracker.frames[1:]):
            fx, _R = self._pair_rot.get((a.kf, b.kf), (math.nan, None))
            if not abs(fx / K[0, 0] - 1.0) <= 0.02:     # new, or fitted at a focal since moved (angle ~ flow / f)
                shared = self._shared(a, b, tracker.rejected)
                self._pair_rot[(a.kf, b.kf)] = (K[0, 0], None if shared is None else _pair_rotation(*shared, K))

    def _pair_chain(self, frames_kf: list[int]) -> list[np.ndarray]:
        """The orientations (4, 4) T_world_cam, rotation only, that chaining the pair rotations gives. A pair that
        shares too few tracks (a gap: the tracker restarted) takes the bundle's relative rotation: a gap must not
        cut a turn's rotation out of the window's."""
        out = [np.eye(4)]
        for a, b in zip(frames_kf, frames_kf[1:]):
            R = self._pair_rot.get((a, b), (0.0, None))[1]
            if R is None:
                R = self.poses[b][:3, :3].T @ self.poses[a][:3, :3] if a in self.poses and b in self.poses else np.eye(3)
            T = out[-1].copy()
            T[:3, :3] = T[:3, :3] @ R.T
            out.append(T)
        return out

    @staticmethod
    def _shared(a: FrameTracks, b: FrameTracks, rejected: set[int]) -> tuple[np.ndarray, np.ndarray] | None:
        """The pixels (N, 2) float64 in a and in b of the tracks both keyframes see (not rejected), or None when
        fewer than 20 are shared."""
        ia = {int(t): j for j, t in enumerate(a.ids.tolist()) if int(t) not in rejected}
        pairs = [(ia[int(t)], j) for j, t in enumerate(b.ids.tolist()) if int(t) in ia]
        if len(pairs) < 20:
            return None
        return (a.pts[[p for p, _ in pairs]].astype(np.float64), b.pts[[q for _, q in pairs]].astype(np.float64))

    def _essential(self, a: FrameTracks, b: FrameTracks, K: np.ndarray, depth_at: DepthAt, rejected: set[int]
                   ) -> np.ndarray | None:
        """T_world_cam of keyframe b from the essential matrix with keyframe a (posed), or None. The baseline is
        the previous step's length; for the window's first pair, the median ratio of learned depth to the
        triangulated depth (1 m when the net gives nothing usable)."""
        shared = self._shared(a, b, rejected)
        if shared is None:
            return None
        pa, pb = shared
        motion = _relative_motion(pa, pb, K)
        if motion is None:
            return None
        R, t, inl = motion
        T_ab = np.eye(4)                                  # x_b = R x_a + t: camera a -> camera b
        T_ab[:3, :3], T_ab[:3, 3] = R, t
        Ta = self.poses[a.kf]
        steps = sorted(self.poses)
        before = [k for k in steps if k < a.kf]
        if before:
            scale = float(np.linalg.norm(Ta[:3, 3] - self.poses[before[-1]][:3, 3]))
        else:
            scale = self._depth_scale(pa[inl], pb[inl], K, T_ab, a.kf, depth_at)
        T_ab[:3, 3] *= max(scale, 1e-6)
        return Ta @ np.linalg.inv(T_ab)

    def _rotation_step(self, a: FrameTracks, b: FrameTracks, K: np.ndarray, rejected: set[int]) -> np.ndarray | None:
        """T_world_cam of keyframe b when neither PnP nor the essential matrix gives one: the rotation from a to b
        fitted to the shared tracks' rays (Kabsch, twice, the second time without rays more than 3x the median
        angle off), and the previous step's translation (constant velocity). Why: in a fast turn a pair has
        little translation for its rotation, recoverPose keeps too few points in front of both cameras, and the
        landmarks from a round ago have left the view; a keyframe then started at its predecessor's pose, 5-10
        deg off, and LM stalled (measured: a synthetic corner with movers at 1242x375, three such keyframes in
        one round, the window cost 10^4 at the start and K never left its start value)."""
        shared = self._shared(a, b, rejected)
        if shared is None:
            return None
        R = _ray_rotation(*shared, K)
        Ta = self.poses[a.kf]
        before = [k for k in sorted(self.poses) if k < a.kf]
        step = np.linalg.inv(self.poses[before[-1]]) @ Ta if before else np.eye(4)
        Tb = Ta @ step
        Tb[:3, :3] = Ta[:3, :3] @ R.T
        return Tb

    @staticmethod
    def _depth_scale(pa: np.ndarray, pb: np.ndarray, K: np.ndarray, T_ab: np.ndarray, kf: int, depth_at: DepthAt
                     ) -> float:
        """Metric length of a unit-baseline pair: median of learned depth / triangulated depth in camera a."""
        P0 = K @ np.eye(3, 4)
        P1 = K @ T_ab[:3]
        X = cv2.triangulatePoints(P0, P1, pa.T, pb.T)
        z = X[2] / X[3]
        d = np.asarray(depth_at(kf, pa), np.float64)
        ok = np.isfinite(d) & (d > 0.1) & (d < 500.0) & np.isfinite(z) & (z > 1e-3)
        if ok.sum() < 10:
            return 1.0
        # A step between keyframes of a vehicle is centimetres to metres; outside that the net's depth is not metric
        # (measured: a live node's first window started 1e-3 too small and every landmark failed the depth tests).
        return float(np.clip(np.median(d[ok] / z[ok]), 0.02, 5.0))

    def _triangulate(self, tracker: WindowTracker, depth_at: DepthAt, train_kf: set[int]) -> None:
        """Landmarks for the unplaced tracks whose rays, from their first posed training observation to their
        latest, are at least min_parallax_deg apart: linear triangulation over those two views, kept when in front
        of both and within 2 px of both observations. Training keyframes only: a held-out keyframe's pose is never
        solved, and a landmark triangulated from it starts wherever that pose's error puts it."""
        cfg = self.config
        K = self.camera.K
        Kinv = np.linalg.inv(K)
        first: dict[int, tuple[int, np.ndarray]] = {}
        last: dict[int, tuple[int, np.ndarray]] = {}
        for f in tracker.frames:
            if f.kf not in self.poses or f.kf not in train_kf:
                continue
            for t, p in zip(f.ids.tolist(), f.pts):
                if t in self.points or t in tracker.rejected:
                    continue
                first.setdefault(t, (f.kf, p))
                last[t] = (f.kf, p)
        cand = [t for t in first if last[t][0] != first[t][0]]
        if not cand:
            return
        cos_min = math.cos(math.radians(cfg.min_parallax_deg))
        by_pair: dict[tuple[int, int], list[int]] = {}
        for t in cand:
            by_pair.setdefault((first[t][0], last[t][0]), []).append(t)
        for (ka, kb), ts in by_pair.items():
            Ta, Tb = self.poses[ka], self.poses[kb]
            pa = np.array([first[t][1] for t in ts], np.float64)
            pb = np.array([last[t][1] for t in ts], np.float64)
            ra = (Ta[:3, :3] @ (Kinv @ np.c_[pa, np.ones(len(ts))].T)).T
            rb = (Tb[:3, :3] @ (Kinv @ np.c_[pb, np.ones(len(ts))].T)).T
            cos = np.sum(ra * rb, 1) / (np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1))
            sel = np.nonzero(cos < cos_min)[0]
            if not len(sel):
                continue
            Pa = K @ np.linalg.inv(Ta)[:3]
            Pb = K @ np.linalg.inv(Tb)[:3]
            Xh = cv2.triangulatePoints(Pa, Pb, pa[sel].T, pb[sel].T)
            X = (Xh[:3] / Xh[3]).T
            for j, x in zip(sel, X):
                ok = np.all(np.isfinite(x))
                for T, p in ((Ta, pa[j]), (Tb, pb[j])):
                    if not ok:
                        break
                    pc = T[:3, :3].T @ (x - T[:3, 3])
                    ok = pc[2] > 0 and float(np.hypot(*(K @ (pc / pc[2]))[:2] - p)) < 2.0
                if ok:
                    self.points[ts[j]] = x
                    d = depth_at(ka, pa[j:j + 1])[0] if cfg.depth_prior_rel > 0 else math.nan
                    if math.isfinite(d) and 0.1 < d < 500.0:
                        self.priors[ts[j]] = (ka, float(d))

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
            if all((self.poses[frames_kf[fi]][:3, :3].T @ (x - self.poses[frames_kf[fi]][:3, 3]))[2] > 0
                   for fi, _ in lst if frames_kf[fi] in self.poses):
                out[tid] = lst
        return out

    # -- the round's solve ---------------------------------------------------------------------------------
    def _graph(self, obs: dict[int, list[tuple[int, np.ndarray]]], frames_kf: list[int], K_free: bool,
               anchor: int, cal, kind: CalKind | None = None) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, int]:
        cfg = self.config
        kind = kind or self.kind
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        robust = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345),
                                                gtsam.noiseModel.Isotropic.Sigma(2, cfg.huber_px / 1.345))
        used_kf: set[int] = set()
        n_obs = 0
        fix = self._corrections(obs, frames_kf, kind, np.array([[cal.fx(), 0, cal.px()], [0, cal.fy(), cal.py()],
                                                                [0, 0, 1.0]]))
        for tid, lst in obs.items():
            for fi, p in lst:
                kf = frames_kf[fi]
                p = p - fix[n_obs] if fix is not None else p
                if K_free:
                    graph.add(kind.sfm_factor(gtsam.Point2(*map(float, p)), robust, X(kf), L(tid), KEY_K(0)))
                else:
                    graph.add(kind.projection_factor(gtsam.Point2(*map(float, p)), robust, X(kf), L(tid), cal))
                used_kf.add(kf)
                n_obs += 1
            values.insert(L(tid), gtsam.Point3(*self.points[tid]))
            x0 = self._depth_prior(tid)
            if x0 is not None:
                graph.add(gtsam.PriorFactorPoint3(L(tid), gtsam.Point3(*x0), gtsam.noiseModel.Isotropic.Sigma(
                    3, cfg.depth_prior_rel * self.priors[tid][1])))
            else:   # far points barely constrain their depth: a vague prior keeps the system (and marginals) definite
                T = self.poses[frames_kf[lst[0][0]]]
                r = float(np.linalg.norm(self.points[tid] - T[:3, 3]))
                graph.add(gtsam.PriorFactorPoint3(L(tid), gtsam.Point3(*self.points[tid]),
                                                  gtsam.noiseModel.Isotropic.Sigma(3, cfg.vague_prior_rel
                                                                                   * max(r, 1e-3))))
        for kf in used_kf:
            values.insert(X(kf), gtsam.Pose3(self.poses[kf]))
        if anchor in used_kf:
            graph.add(gtsam.PriorFactorPose3(X(anchor), gtsam.Pose3(self.poses[anchor]),
                                             gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
            origin = self.poses[anchor][:3, 3]
            far = max(used_kf, key=lambda k: float(np.linalg.norm(self.poses[k][:3, 3] - origin)))
            length = float(np.linalg.norm(self.poses[far][:3, 3] - origin))
            if cfg.depth_prior_rel <= 0 and length > 1e-6:
                graph.add(_distance_factor(far, origin, length, 1e-2 * length))
        if K_free:
            values.insert(KEY_K(0), cal)
            graph.add(kind.prior(cal, np.array([1e4, 1e4, 1e-3, 1e4, 1e4])))
            if cfg.aspect_tie:
                graph.add(_aspect_factor(cal.fx() / cal.fy(), 1e-3, kind))
        return graph, values, n_obs

    def _corrections(self, obs: dict[int, list[tuple[int, np.ndarray]]], frames_kf: list[int], kind: CalKind,
                     K: np.ndarray) -> np.ndarray | None:
        """(M, 2) CalKind.correction of every observation in `obs` order at the current poses and points, or None
        when Cal3DS2 is the whole lens."""
        if kind.exact:
            return None
        pcs = [self.poses[frames_kf[fi]][:3, :3].T @ (self.points[tid] - self.poses[frames_kf[fi]][:3, 3])
               for tid, lst in obs.items() for fi, _ in lst]
        return kind.correction(np.array(pcs).reshape(-1, 3), K)

    @silenced
    def solve(self, tracker: WindowTracker, depth_at: DepthAt, train_kf: set[int], free: tuple[str, ...] | None = None
              ) -> WindowResult:
        """One round over the training keyframes of the window; K starts at self.camera (tracking size). Parameters
        not in `free` (default: all, fx fy cx cy and a refined lens' k1 k2) are held at their current values. A warm
        round that fits far worse than the last one is solved again from scratch (`restart_variance_ratio`)."""
        warm, ref = bool(self.poses), self._last_var
        camera, kind, rejected = self.camera, self.kind, set(tracker.rejected)
        res = self._solve_once(tracker, depth_at, train_kf, free)
        if res.ok and warm and res.variance_factor > self.config.restart_variance_ratio * ref:
            kept = (self.poses, self.points, self.priors, self._pair_rot, self.camera, self.kind, set(tracker.rejected))
            self.poses, self.points, self.priors, self._pair_rot = {}, {}, {}, {}
            self.camera, self.kind = camera, kind
            tracker.rejected.clear()
            tracker.rejected.update(rejected)
            fresh = self._solve_once(tracker, depth_at, train_kf, free)
            if fresh.ok and fresh.variance_factor < res.variance_factor:
                res = replace(fresh, restarted=True)
            else:
                self.poses, self.points, self.priors, self._pair_rot, self.camera, self.kind, back = kept
                tracker.rejected.clear()
                tracker.rejected.update(back)
        if res.ok:
            self._last_var = res.variance_factor
        return res

    def _solve_once(self, tracker: WindowTracker, depth_at: DepthAt, train_kf: set[int],
                    free: tuple[str, ...] | None) -> WindowResult:
        cfg = self.config
        free = (*PARAMS, *self.kind.names) if free is None else free
        w, h = self.camera.width, self.camera.height
        self._place(tracker, depth_at, train_kf)
        frames_kf = [f.kf for f in tracker.frames]
        seen = tracker.observations(train_kf, cfg.min_obs)
        obs = self._in_front(seen, frames_kf)
        for tid in seen.keys() - obs.keys():
            # Behind a camera that sees it (an outlier, or a start from a round ago that a new keyframe sees from
            # the other side): dropped, and triangulated again from the poses at the next round. Kept, it would
            # be a folded point of the window (test_window_cheirality's real KITTI case).
            self.points.pop(tid, None)
            self.priors.pop(tid, None)
        train_order = [k for k in frames_kf if k in train_kf]
        if len(train_order) < 3 or len(obs) < 20:
            return self._failed(f"too few tracks in the window ({len(obs)} triangulated landmarks seen "
                                f"{cfg.min_obs}+ times in {len(train_order)} keyframes; a camera that does not "
                                f"translate gives no parallax)")
        cal0 = self.kind.make(self.camera)
        graph, values, n_obs = self._graph(obs, frames_kf, True, train_order[0], cal0)
        held = [i for i, n in enumerate(("fx", "fy", "", "cx", "cy")) if n and n not in free]
        lens_held = bool(self.kind.names) and not set(self.kind.names) <= set(free)
        solve_graph = graph        # the sigmas come from `graph`: what each parameter's marginal would be if free
        if held or lens_held:
            sig = np.full(5, 1e6)
            sig[held] = 1e-6
            solve_graph = gtsam.NonlinearFactorGraph()
            solve_graph.push_back(graph)
            solve_graph.add(self.kind.prior(cal0, sig, radial=1e-6 if lens_held else 1e6))
        try:
            self._behind = Cheirality(np.array([frames_kf[fi] for lst in obs.values() for fi, _ in lst], int),
                                      np.array([t for t, lst in obs.items() for _ in lst], int))
            result = _optimize(solve_graph, values, cfg.iterations, self.pause, self._behind)
            result = self._k_steps(solve_graph, result)
        except RuntimeError as e:    # an indeterminate system (degenerate window): hold
            return self._failed(f"bundle adjustment failed: {str(e).splitlines()[0][:120]}")
        cal = self.kind.at(result)
        if not all(math.isfinite(v) for v in cal.vector()) or cal.fx() <= 0 or cal.fy() <= 0:
            return self._failed("bundle adjustment diverged (non-finite or negative focal length); the window's "
                                "poses and points are kept from the last good solve", diverged=True)
        # Adopt the solution; reject the tracks that still do not fit (movers along their epipolar lines).
        self.kind = self.kind.with_cal(cal)
        for kf in train_order:
            if result.exists(X(kf)):
                self.poses[kf] = result.atPose3(X(kf)).matrix()
        rejected, sq, n = self._adopt_points(result, obs, frames_kf, cal)
        tracker.rejected.update(rejected)
        camera = _camera(cal, w, h)
        n_par = 6 * len(train_order) + 3 * len(obs) + (2 if cfg.aspect_tie else 3) + len(self.kind.names)
        dof = max(2 * n - n_par, 1)
        var = float(2.0 * graph.error(result) / dof)
        if self.pause is not None:
            self.pause()
        sigma, lens_cov = self._sigma(graph, result, var)
        # The rotation the window observed: per axis, the smaller of the bundle's and the pair chain's
        rng, rate = rotation_stats([self.poses[k] for k in train_order])
        rng_p, rate_p = rotation_stats(self._pair_chain(frames_kf))
        rng = {k: min(v, rng_p[k]) for k, v in rng.items()}
        rate = {k: min(v, rate_p[k]) for k, v in rate.items()}
        self.camera = camera
        return WindowResult(camera, sigma, rng, rate, len(train_order), len(obs), n, math.sqrt(sq / max(n, 1)), var,
                            lens=self.kind.lens, lens_cov=lens_cov)

    def _k_steps(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> gtsam.Values:
        """Move K along its Gauss-Newton step, re-fitting the structure at each K (variable projection on K).

        Why: a focal change moves every landmark depth with it, and far points make that direction of the joint
        problem badly nonlinear: LM damps it and crawls (measured on a synthetic corner at 1242x375 from 1.1x f:
        fx 743.8 -> 728.9 px in 39 iterations, ~0.2 px an iteration at the end, truth 719.1). With K pinned the
        structure converges in 3-9 iterations, and the K part of the undamped full step is the Schur complement's
        Newton step for K. A step is kept only when it lowers the joint cost (halved up to twice otherwise)."""
        cfg = self.config
        cost = graph.error(values)
        lin = graph.linearize(values)
        try:    # K's marginal 1-sigma (unit noise): where the data barely observes K, a GN step is unbounded
            cov = np.linalg.inv(lin.marginal([KEY_K(0)], gtsam.EliminateQR).hessian()[0])
            sig = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        except (RuntimeError, np.linalg.LinAlgError):
            return values
        fx = self.kind.at(values).fx()
        if not np.all(np.isfinite(sig)) or sig[0] > cfg.k_steps_max_sigma * fx:
            return values      # (measured: on the straight real KITTI frames the steps ran K off and lost tracks)
        for _ in range(cfg.k_steps):
            if self.pause is not None:
                self.pause()
            try:
                lin = lin if lin is not None else graph.linearize(values)
                dk = lin.optimize(gtsam.EliminateQR).at(KEY_K(0))
            except RuntimeError:     # indeterminate even with QR: keep the joint solve's K
                break
            lin = None              # the next step linearises at the values this one moves to
            if not np.all(np.isfinite(dk)) or float(np.abs(dk).max()) < 0.05:
                break
            free = sig > 1e-5              # skew and held parameters are pinned by priors (1e-6)
            dk = dk * min(1.0, float(np.min(3.0 * sig[free] / np.maximum(np.abs(dk[free]), 1e-12))))
            cal = self.kind.at(values)
            for t in (1.0, 0.5, 0.25):
                k_new = cal.retract(t * dk)
                start = gtsam.Values(values)
                start.update(KEY_K(0), k_new)
                trial = _optimize(self._pinned(graph, k_new), start, cfg.k_inner_iterations, self.pause,
                                  self._behind)
                trial_cost = graph.error(trial)
                if math.isfinite(trial_cost) and trial_cost < cost:
                    values, cost = trial, trial_cost
                    break
            else:
                break
        return values

    def _pinned(self, graph: gtsam.NonlinearFactorGraph, cal) -> gtsam.NonlinearFactorGraph:
        """`graph` with the calibration (lens included) held at `cal` by a tight prior."""
        pinned = gtsam.NonlinearFactorGraph()
        pinned.push_back(graph)
        pinned.add(self.kind.prior(cal, np.full(5, 1e-6), radial=1e-6))
        return pinned

    def _adopt_points(self, result: gtsam.Values, obs: dict[int, list[tuple[int, np.ndarray]]],
                      frames_kf: list[int], cal) -> tuple[set[int], float, int]:
        """Points from the solve; -> (tracks with a residual above outlier_px, sum of squared inlier residuals
        in px^2, inlier observation count)."""
        K = np.array([[cal.fx(), 0, cal.px()], [0, cal.fy(), cal.py()], [0, 0, 1.0]])
        owner, pcs, seen = [], [], []
        for tid, lst in obs.items():
            x = np.asarray(result.atPoint3(L(tid)))
            self.points[tid] = x
            for fi, p in lst:
                T = self.poses[frames_kf[fi]]
                pcs.append(T[:3, :3].T @ (x - T[:3, 3]))
                seen.append(p)
                owner.append(tid)
        if not owner:
            return set(), 0.0, 0
        pc, seen_px, owner_a = np.array(pcs), np.array(seen, np.float64), np.array(owner)
        front = pc[:, 2] > 1e-6
        r = np.full(len(pc), np.inf)
        # one projection for every observation (through the lens: one cv2 call, not one per observation)
        r[front] = np.linalg.norm(self.kind.project(pc[front], K) - seen_px[front], axis=1)
        worst: dict[int, float] = {}
        for tid, v in zip(owner_a.tolist(), r.tolist()):
            worst[tid] = max(worst.get(tid, 0.0), v)
        bad = {tid for tid, v in worst.items() if v > self.config.outlier_px}
        keep = np.array([t not in bad for t in owner_a.tolist()], bool)
        return bad, float(np.sum(r[keep] ** 2)), int(keep.sum())

    def _sigma(self, graph: gtsam.NonlinearFactorGraph, result: gtsam.Values, var: float
               ) -> tuple[dict[str, float], np.ndarray | None]:
        """1-sigma of fx, fy, cx, cy (tracking px) from the marginal covariance x the variance factor, and the
        (2, 2) covariance of a refined k1, k2 (else None); inf when the marginal cannot be computed (an
        indeterminate window)."""
        # QR elimination down to K: Marginals' Cholesky declares ill-conditioned (not singular) windows
        # indeterminate (measured: a 5012-dim window with smallest Hessian eigenvalue 0.016 failed).
        try:
            info, _ = graph.linearize(result).marginal([KEY_K(0)], gtsam.EliminateQR).hessian()
            cov = np.linalg.inv(info) * max(var, 1e-12)
        except (RuntimeError, np.linalg.LinAlgError):    # singular: e.g. a window with no usable geometry
            return {n: math.inf for n in PARAMS}, (np.full((2, 2), np.inf) if self.kind.names else None)
        d = np.sqrt(np.maximum(np.diag(cov), 0.0))
        return ({"fx": float(d[0]), "fy": float(d[1]), "cx": float(d[3]), "cy": float(d[4])},
                cov[5:7, 5:7].copy() if self.kind.names else None)

    def _failed(self, reason: str, diverged: bool = False) -> WindowResult:
        z = {"pitch": 0.0, "yaw": 0.0, "roll": 0.0}
        return WindowResult(self.camera, {n: math.inf for n in PARAMS}, dict(z), dict(z), 0, 0, 0, math.nan,
                            math.nan, ok=False, reason=reason, diverged=diverged)

    # -- the gate's geometric A/B --------------------------------------------------------------------------
    @silenced
    def held_out_cost(self, tracker: WindowTracker, camera: PinholeCamera, held_kf: set[int], train_kf: set[int],
                      lens: LensDistortion | None = None) -> float:
        """Cross-validated reprojection cost of K = `camera` (tracking size): the training keyframes' poses and
        landmarks are re-fitted with K fixed there (ab_iterations LM iterations, warm-started), then each held-out
        keyframe gets its pose by PnP at that K on those landmarks, and its observations of them are scored with
        the Huber cost (huber_px) per observation, a residual beyond outlier_px counted as outlier_px (as a point
        behind the camera is): a few wild observations must not outweigh the rest (measured, real KITTI pixels
        through a +-12 deg turn: uncapped means jumped 0.6 -> 10 -> 51 between rounds). The held-out keyframes
        never shape the structure they are scored against; a re-fit of their own landmarks (two views, free points)
        could absorb a wrong K almost entirely (measured: a 1 % against a 15 % wrong focal scored within 0.01 %).
        NaN when there is nothing to compare on. lens: the camera's D (refine_distortion), else the window's."""
        cfg = self.config
        kind = CalKind(lens if lens is not None else self.kind.lens, False, self.kind.r_max)
        frames_kf = [f.kf for f in tracker.frames]
        obs = self._in_front(tracker.observations(train_kf, cfg.min_obs), frames_kf)
        train_order = [k for k in frames_kf if k in train_kf and k in self.poses]
        held = [f for f in tracker.frames if f.kf in held_kf]
        if len(train_order) < 3 or len(obs) < 20 or not held:
            return math.nan
        saved_poses, saved_points = dict(self.poses), dict(self.points)
        try:
            graph, values, _ = self._graph(obs, frames_kf, False, train_order[0], kind.make(camera), kind)
            result = _optimize(graph, values, cfg.ab_iterations, self.pause)
            pts = {tid: np.asarray(result.atPoint3(L(tid))) for tid in obs}
        except RuntimeError:
            return math.nan
        finally:
            self.poses, self.points = saved_poses, saved_points
        K, h = camera.K, cfg.huber_px
        total, n = 0.0, 0
        for f in held:
            sel = [j for j, t in enumerate(f.ids.tolist()) if t in pts]
            if len(sel) < 12:
                continue
            obj = np.array([pts[int(f.ids[j])] for j in sel], np.float64)
            img = f.pts[sel].astype(np.float64)
            ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, kind.cv_d, iterationsCount=100,
                                                     reprojectionError=4.0, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
            if not ok or inl is None or len(inl) < 12:
                continue
            inl = inl.reshape(-1)
            ok, rvec, tvec = cv2.solvePnP(obj[inl], img[inl], K, kind.cv_d, rvec, tvec, True,
                                          cv2.SOLVEPNP_ITERATIVE)
            pc = (cv2.Rodrigues(rvec)[0] @ obj.T + tvec.reshape(3, 1)).T
            front = pc[:, 2] > 1e-6
            r = np.full(len(pc), cfg.outlier_px)  # behind the camera, or beyond outlier_px: an outlier's cost
            r[front] = np.minimum(np.linalg.norm(kind.project(pc[front], K) - img[front], axis=1), cfg.outlier_px)
            total += float(np.where(r <= h, 0.5 * r * r, h * (r - 0.5 * h)).sum())
            n += len(r)
        return total / n if n else math.nan

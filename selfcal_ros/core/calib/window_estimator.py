"""The geometric estimator of the default path: keyframes -> long tracks -> GTSAM window bundle -> evidence.

`WindowEstimator` owns the tracker (tracks.py), the bundle state (window_ba.py) and the learned depth of each
keyframe (it only sets the window's metric scale). The calibrator pushes keyframes as they arrive; a round, on the
worker thread, tracks the keyframes pushed since the last one, solves the window, and turns the solve into the
gate's evidence: per parameter, whether the data observes it (window rotation about the right axis and a small
marginal sigma).

Keyframes are split by index: every `holdout_every`-th is held out of the solve and only scores K in the gate's
geometric A/B (`held_out_cost`), so the A/B never judges a K on the observations it was fitted to.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from selfcal_ros.core.calib.tracks import TrackerConfig, WindowTracker
from selfcal_ros.core.calib.window_ba import PARAMS, CalKind, WindowBundle, WindowConfig, WindowResult
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.cameras.distorted import LENS_PARAMS, NO_LENS, DistortedPinhole, LensDistortion
from selfcal_ros.core.keyframes import Keyframe

DepthBatch = Callable[[torch.Tensor], torch.Tensor]   # (B, 3, h, w) [0, 1] -> (B, 1, h, w) z-depth


@dataclass(frozen=True)
class Evidence:
    """What one window round says about each parameter (image-size pixels)."""
    result: WindowResult
    candidate: PinholeCamera             # at the image size
    sigma_px: dict[str, float]           # 1-sigma at the image size
    observed: dict[str, bool]            # rotation and sigma support a change
    why: dict[str, str]                  # per unobserved parameter: what it lacked
    excitation: dict[str, float]         # deg: window ranges ("yaw", "pitch") and rates ("yaw_rate", ...)
    ms_per_keyframe: float


@dataclass(frozen=True)
class NoEvidence:
    """A round without evidence: a one-line reason to hold, and whether the solve diverged (it was rolled back)."""
    reason: str
    diverged: bool = False


@dataclass
class WindowEstimator:
    window: int = 64
    holdout_every: int = 4
    min_rotation_deg: float = 5.0        # window rotation range about an axis before it observes anything
    max_sigma_focal: float = 0.01        # 1-sigma of the focal relative to it
    max_sigma_px: float = 4.0            # 1-sigma of cx, cy in image pixels
    aspect_tie: bool = True
    # A turn this large also observes the other principal-point coordinate (see _evidence). inf = never.
    cross_rotation_deg: float = 45.0
    # The marginal sigma assumes unbiased tracks. Measured on synthetic turns (640x192, 60 frames, 15 % nominal,
    # seeds 0-5 and 11, tracks renewed every 8 keyframes): |error| / sigma of fx at most 1.3, of cx up to 2.7 and
    # of cy up to 3.4 (KLT drift along the weak directions). Sigmas are reported this many times larger, so that
    # the gate's "min_change_sigmas" means what it says.
    sigma_inflation_focal: float = 1.5
    sigma_inflation: float = 3.0         # cx, cy
    # A parameter is solved for only once the window's rotation observes it (the `need` of _evidence, as of the
    # previous round: min_rotation_deg about its axis); until then it stays at the start's (published) value, in
    # the solve too, not only at the gate. Why: early windows (3-4 deg of yaw) let the principal point and the
    # focal wander along a flat valley, and later rounds warm-started from there (measured: D-held distorted turns,
    # seed 2, 640x192: cx -41 px in round 1, fx still +7.5 % after 33 rounds; held until excited: fx +1.15 %,
    # cx -2.0 px). A hold by the marginal sigma instead (free within 2-4x the gate's limit) cost the start-
    # independence at 1242x375 (fx spread 0.36 %, cx 2.5 px over four starts).
    hold_unexcited: bool = True
    # A principal-point coordinate still held (its own axis unexcited) is solved for once the window has turned
    # this far about the other axis, as a nuisance: its evidence stays unobserved, so the gate keeps publishing its
    # old value, but the solve no longer bends the focal around a wrong one. Why: a wrong cy held through a 98 deg
    # turn biased the focal (measured, bench_odometry_turn's stand-in seed 33 from 0.85 x f, cx +20 px: cy 0 / -10 /
    # +10 px off gave fx +0.29 / +1.03 / +1.49 %; solved as a nuisance from 20 deg of yaw: +0.03 / -0.11 % at
    # -10 / +10, the solved cy within 0.5 px of the truth at the clip's end). S-curve turns (under 20 deg) are
    # unchanged. inf = never.
    nuisance_rotation_deg: float = 20.0
    config: WindowConfig = field(default_factory=WindowConfig)
    pause: Callable[[], None] | None = None    # handed to the bundle: called between solver iterations
    # The lens of the raw frames (the nominal's D), held while K is learned: see CalKind. Set it with set_lens.
    distortion: LensDistortion | None = None
    # Also estimate k1, k2 (the rest of D held): candidates are then DistortedPinhole, and a start's own lens (a
    # DistortedPinhole start) is where the solve begins.
    refine_distortion: bool = False
    max_sigma_lens_px: float = 2.0       # 1-sigma of k1, k2 as image px of displacement at the image rim
    sigma_inflation_lens: float = 1.5
    tracker: WindowTracker = field(init=False)
    bundle: WindowBundle | None = field(init=False, default=None)
    _pending: list[Keyframe] = field(init=False, default_factory=list)
    _depth: dict[int, np.ndarray] = field(init=False, default_factory=dict)     # kf -> (h, w) net-size depth
    keyframe_ms: list[float] = field(init=False, default_factory=list)        # per-keyframe round cost
    _track_size: tuple[int, int] = field(init=False, default=(0, 0))          # (h, w) of the tracking images
    _solvable: set[str] = field(init=False, default_factory=set)   # what the last round's rotation excited
    _lens_changed: bool = field(init=False, default=False)   # set_lens since the last round: rebuild the bundle

    def __post_init__(self) -> None:
        self.tracker = WindowTracker(TrackerConfig(), self.window)

    def reset(self) -> None:
        """Forget tracks, poses and points (a size change, a time jump, a new reference)."""
        self.tracker.reset()
        self.bundle = None
        self._solvable = set()
        self._pending.clear()
        self._depth.clear()

    def set_lens(self, lens: LensDistortion | None) -> None:
        """A new lens D: the next round restarts the solve from its start K (the tracks are kept, they are raw).
        Only flagged here: a caller on another thread (the node's camera_info callback) must not wait for a round,
        and the round in flight keeps the bundle it has."""
        if lens != self.distortion:
            self.distortion = lens
            self._lens_changed = True

    def _kind(self, start: PinholeCamera) -> CalKind:
        """The calibration variable a solve from `start` uses: its lens when refined, else the held one."""
        lens = (start.lens or self.distortion or NO_LENS) if self.refine_distortion else self.distortion
        return CalKind.fitted(lens, self.refine_distortion, start.pinhole)

    def restart_from(self, camera: PinholeCamera) -> None:
        """The next solve starts K (and a refined lens) from `camera`; tracks, poses and points are kept."""
        if self.bundle is not None:
            b = self.bundle.camera
            self.bundle.camera = camera.pinhole.scaled(b.width, b.height)
            self.bundle.kind = self._kind(camera)

    @property
    def track_size(self) -> tuple[int, int]:
        """(h, w) of the tracking images, (0, 0) before the first round."""
        return self._track_size

    @property
    def excited(self) -> frozenset[str]:
        """The parameters the last round's window rotation excited (solved for, not pinned)."""
        return frozenset(self._solvable)

    def push(self, kf: Keyframe) -> None:
        """A new keyframe (needs kf.grey at the tracking size); tracked at the next round, on the worker.

        At most the newest `window` wait: the window keeps no more, so older ones would only be tracked to be
        dropped, and a round slowed by a long backlog lets the next one grow (measured in the node at 30 Hz of
        1242x375 from a reliable publisher: 7000 keyframes waiting, 23 GB, the node killed). A dropped stretch is
        a gap the tracker follows across or restarts at, with its reason."""
        self._pending.append(kf)
        if len(self._pending) > self.window:
            del self._pending[:len(self._pending) - self.window]

    def is_held(self, kf: int) -> bool:
        return self.holdout_every > 0 and kf % self.holdout_every == self.holdout_every - 1

    @torch.no_grad()
    def _ingest(self, depth_fn: DepthBatch) -> int:
        """Learned depth (or the known one) and tracks of the pending keyframes -> how many."""
        pending, self._pending = self._pending, []
        if not pending:
            return 0
        images = torch.stack([k.image for k in pending])
        need = [i for i, k in enumerate(pending) if k.depth is None]
        depth = depth_fn(images[need]) if need else None
        for j, i in enumerate(need):
            self._depth[pending[i].index] = depth[j, 0].float().cpu().numpy()
        for k in pending:
            if k.depth is not None:
                self._depth[k.index] = k.depth[0].float().cpu().numpy()
            self.tracker.add(k.index, k.stamp, k.grey)
        alive = {f.kf for f in self.tracker.frames}
        for kf in [k for k in self._depth if k not in alive]:
            del self._depth[kf]
        return len(pending)

    def _depth_at(self, kf: int, pts: np.ndarray) -> np.ndarray:
        """(N, 2) tracking pixels of keyframe kf -> (N,) learned depth (NaN where unknown)."""
        d = self._depth.get(kf)
        if d is None:
            return np.full(len(pts), np.nan)
        grey_h, grey_w = self._track_size
        h, w = d.shape
        u = np.clip(np.round((pts[:, 0] + 0.5) * w / grey_w - 0.5).astype(int), 0, w - 1)
        v = np.clip(np.round((pts[:, 1] + 0.5) * h / grey_h - 0.5).astype(int), 0, h - 1)
        return d[v, u].astype(np.float64)

    def run_round(self, start: PinholeCamera, depth_fn: DepthBatch, free: tuple[str, ...] = PARAMS
                  ) -> Evidence | NoEvidence:
        """Track what arrived, solve the window from `start` (image size; the warm start is the previous solve
        unless None or of another size), and weigh the evidence. -> Evidence, or why there is none."""
        t0 = time.perf_counter()
        if not self._pending and not self.tracker.frames:
            return NoEvidence("no keyframes with a tracking image")
        if self._pending:
            self._track_size = self._pending[-1].grey.shape[:2]
        grey_h, grey_w = self._track_size
        if self._lens_changed:
            self.bundle, self._lens_changed = None, False
        if self.bundle is None or (self.bundle.camera.width, self.bundle.camera.height) != (grey_w, grey_h):
            self.bundle = WindowBundle(start.pinhole.scaled(grey_w, grey_h), self.config, pause=self.pause,
                                       kind=self._kind(start))
            self._solvable = set()
        lost = self.tracker.lost_all
        lens, K = self.bundle.kind.lens, self.bundle.camera.K     # the pair test sees undistorted tracks
        self.tracker.undistort = None if lens is None else (lambda p: lens.undistort(p, K))
        new = self._ingest(depth_fn)
        train = {f.kf for f in self.tracker.frames if not self.is_held(f.kf)}
        free = free + (LENS_PARAMS if self.refine_distortion else ())
        if self.hold_unexcited:
            free = self._hold_unexcited(start, free)
        res = self.bundle.solve(self.tracker, self._depth_at, train, free)
        ms = 1000.0 * (time.perf_counter() - t0) / max(new, 1)
        self.keyframe_ms.append(ms)
        del self.keyframe_ms[:-1000]
        if not res.ok:
            self.restart_from(start)                             # a failed solve is no warm start
            if self.tracker.lost_all > lost:
                first = self.tracker.frames[0].kf
                return NoEvidence(f"every track was lost, the window restarted at keyframe {first}; {res.reason}")
            return NoEvidence(res.reason, res.diverged)
        return self._evidence(res, start, ms)

    def _hold_unexcited(self, start: PinholeCamera, free: tuple[str, ...]) -> tuple[str, ...]:
        """`free` less what the last round's rotation did not excite; those go back to the start's values."""
        use = tuple(n for n in free if n in self._solvable)
        at = start.pinhole.scaled(self.bundle.camera.width, self.bundle.camera.height)
        self.bundle.camera = self.bundle.camera.with_values({n: getattr(at, n) for n in PARAMS if n not in use})
        if self.refine_distortion and not set(LENS_PARAMS) <= set(use):
            self.bundle.kind = self._kind(start)
        return use

    def _evidence(self, res: WindowResult, start: PinholeCamera, ms: float) -> Evidence:
        W, H = start.width, start.height
        cand = res.camera.scaled(W, H)
        if self.refine_distortion:
            cand = DistortedPinhole.of(cand, res.lens)
        sx, sy = W / res.camera.width, H / res.camera.height
        kf, k = self.sigma_inflation_focal, self.sigma_inflation
        sigma = {"fx": kf * res.sigma["fx"] * sx, "fy": kf * res.sigma["fy"] * sy, "cx": k * res.sigma["cx"] * sx,
                 "cy": k * res.sigma["cy"] * sy}
        if self.refine_distortion:       # k1, k2 together: the rim displacement their covariance allows
            lens_px = self.sigma_inflation_lens * cand.radial_sigma_px(res.lens_cov)
            sigma.update({n: lens_px for n in LENS_PARAMS})
        yaw, pitch = res.rotation_range_deg["yaw"], res.rotation_range_deg["pitch"]
        # Yaw observes fx and cx, pitch fy and cy; one tied focal is observed by either. cy from yaw alone comes
        # only through second-order terms, and measured on synthetic turns (1.4 deg of pitch) it ran 5-18 px off
        # with a 1.4 px sigma: so the principal point needs rotation about its own axis.
        # A large turn is the exception: over a corner (synthetic, 1242x375, 98 deg of yaw, 1.2-2.7 deg of pitch,
        # seeds 0, 1, 2, 4 from 0.9 or 1.1 x f) cy came within 2.7 px with a 1.5-4 px sigma, through the perspective
        # terms, so `cross_rotation_deg` of rotation about one axis also observes the other coordinate. Session 7
        # turned it off (movers, noise and exposure: corner seeds 5-7 published cy 2.7 / 4.3 / 6.6 px off, worse
        # than the nominal's 3.5 px in two of three). Back on since session 34, once the track front end (affine
        # refinement, misalignment monitoring) and the cy nuisance solve were in: corner seeds 5-9 then ended cy
        # -1.3 / -1.0 / +0.7 / -0.4 / +0.6 px from +-3.5, and the 16 turn stand-ins within 1.5 px from 4-10 px off
        # (bench/NOTES.md, sessions 33-34). Below it, cy keeps its published value.
        cross = self.cross_rotation_deg
        need = {"fx": (max(yaw, pitch) if self.aspect_tie else yaw), "fy": (max(yaw, pitch) if self.aspect_tie
                else pitch), "cx": yaw if pitch < cross else max(yaw, pitch),
                "cy": pitch if yaw < cross else max(yaw, pitch)}
        # k1, k2: like the focal they trade with (a radial change is nearly a focal change near the centre)
        need.update({n: max(yaw, pitch) for n in LENS_PARAMS if n in sigma})
        self._solvable = {n for n in sigma if need.get(n, 0.0) >= self.min_rotation_deg}
        self._solvable |= {n for n, other in (("cy", yaw), ("cx", pitch)) if other >= self.nuisance_rotation_deg}
        if (self.aspect_tie or self.config.aspect_tie) and {"fx", "fy"} & self._solvable:
            self._solvable |= {"fx", "fy"}    # the bundle ties them: one focal, excited by either axis
        observed, why = {}, {}
        for n in sigma:
            rel = sigma[n] / (cand.fx if n == "fx" else cand.fy) if n in ("fx", "fy") else None
            max_px = self.max_sigma_lens_px if n in LENS_PARAMS else self.max_sigma_px
            if need[n] < self.min_rotation_deg:
                observed[n], why[n] = False, f"{need[n]:.1f} deg of rotation < {self.min_rotation_deg:g}"
            elif rel is not None and not rel <= self.max_sigma_focal:
                observed[n], why[n] = False, f"1-sigma {100 * rel:.2f} % > {100 * self.max_sigma_focal:.2f} %"
            elif rel is None and not sigma[n] <= max_px:
                observed[n], why[n] = False, f"1-sigma {sigma[n]:.2f} px > {max_px:g} px"
            else:
                observed[n] = True
        if self.aspect_tie:                     # one focal: fx and fy move together or not at all
            both = observed["fx"] and observed["fy"]
            observed["fx"] = observed["fy"] = both
        if self.refine_distortion:    # the focal and the radial terms trade: they move together or not at all
            group = ("fx", "fy", *LENS_PARAMS)
            joint = all(observed[n] for n in group)
            observed.update({n: joint for n in group})
        exc = {"yaw": yaw, "pitch": pitch, "yaw_rate": res.rotation_rate_deg["yaw"],
               "pitch_rate": res.rotation_rate_deg["pitch"]}
        return Evidence(res, cand, sigma, observed, why, exc, ms)

    def held_out_cost(self, camera: PinholeCamera) -> float:
        """The gate's A/B score of `camera` (any size): robust reprojection cost on the held-out keyframes."""
        if self.bundle is None:
            return math.nan
        w, h = self.bundle.camera.width, self.bundle.camera.height
        held = {f.kf for f in self.tracker.frames if self.is_held(f.kf)}
        train = {f.kf for f in self.tracker.frames} - held
        lens = camera.lens
        return self.bundle.held_out_cost(self.tracker, camera.pinhole.scaled(w, h), held, train, lens)

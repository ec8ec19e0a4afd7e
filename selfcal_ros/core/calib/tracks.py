"""Corner tracks that persist across keyframes: the geometric front end of the window estimator.

Why long tracks: a triplet sees one frame of rotation, a track kept over a turn sees tens of degrees, and that
rotation is what makes the focal length and the principal point observable (docs/DESIGN.md, "real video").
Each new keyframe:
- pyramidal LK from the previous keyframe, kept only where the backward flow returns within `fb_px`;
- fundamental-matrix RANSAC on the pair: a point that breaks the dominant (static-scene) epipolar geometry is an
  independently moving object, and its whole track is rejected;
- replenishment up to `max_corners`, away from the surviving tracks, at the full tracking resolution;
- where LK's window is large enough (`affine_min_side`), each track's point is refined by fitting its birth
  template with an affine warp (affine_klt.py): LK's translated window errs where the scene deforms it;
  a refined track whose patch has drifted off that template by more than `max_misalignment_px` ends there (the
  NCC drop priced in pixels, after the sensor noise's share; an NCC floor, `min_template_ncc`, is the option);
- a track older than `max_track_age` keyframes (`affine_track_age` where refined) goes on under a new id
  (bounded KLT drift per landmark);
- when no track survives (a cut, a cover), the window restarts at that keyframe.
Images are normalised to one mean and contrast first (exposure changes).
Pure numpy + OpenCV; no torch, no ROS.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

from selfcal_ros.core.calib.affine_klt import patch_offsets, refine_affine, sample_templates, template_ncc

_LK = dict(maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))


def normalise_grey(grey: np.ndarray, mean: float = 128.0, std: float = 48.0) -> np.ndarray:
    """(h, w) uint8 -> the same with this mean and standard deviation (unchanged when it has no contrast)."""
    m, sd = cv2.meanStdDev(grey)
    m, sd = float(m[0, 0]), float(sd[0, 0])
    if sd < 1.0:
        return grey
    out = grey.astype(np.float32) * (std / sd) + (mean - m * std / sd)
    return np.clip(out, 0.0, 255.0).astype(np.uint8)


@dataclass
class FrameTracks:
    """One keyframe's observations: ids (N,) int64 track ids, pts (N, 2) float32 pixels at the tracking size."""
    kf: int
    stamp: float
    ids: np.ndarray
    pts: np.ndarray


@dataclass
class TrackerConfig:
    max_corners: int = 600
    min_distance_px: float = 12.0
    quality: float = 0.005
    fb_px: float = 1.0              # forward-backward round trip allowed, tracking pixels
    ransac_px: float = 1.0          # epipolar distance of an inlier, tracking pixels
    min_pair_tracks: int = 20       # below this a pair has no usable geometry: the tracks are restarted
    # A track older than this many keyframes continues under a new id (a new landmark from where it is now):
    # chained LK drifts a little per pair and the drift adds up along a track (measured on synthetic turns,
    # 640x192: median 0.5 px off the true projection after one pair, 1.5 px after 4, 2.8 px after 8). 0 = no limit.
    max_track_age: int = 8
    # LK's window side at a `lk_reference_width`-pixel-wide image, scaled to the tracking width (odd, >= 9), so that
    # it covers the same angle of the scene at any resolution. Why: a window that covers more of the scene more
    # often straddles a depth edge or a steeply foreshortened road, and LK then slides. Measured against the
    # renderer's true correspondences (synthetic turns, 640x192, seed 0, smooth-depth corners): a 21 px window
    # drifted 0.51 px in one pair and 3.1 px over 8; an 11 px one 0.23 and 0.97 px. At 1242x375 (corner, movers,
    # noise) the two sizes tracked alike (0.09-0.10 px a pair).
    lk_window_px: int = 21
    lk_reference_width: int = 1242
    # Affine refinement against the birth template where LK's window side is at least this (from ~560 px wide at
    # the reference 21 px; 640x192 gives an 11 px window). At 1242x375 it took the median error of observations 4+
    # keyframes old from 0.35 to 0.20 px (test_affine_klt; bench/NOTES.md "Session 22"). At 640x192 it is what
    # makes cx observable, with the misalignment monitoring that needs it: turns replays, 15 % off, fresh seeds
    # 14-17, fx -1.09 / +1.54 / +1.66 / +0.98 % with cx held 9.42 px off at a 15 px minimum, +0.20 / -0.07 /
    # +0.85 / +0.35 % with cx within 2.3 px at 11 (bench/NOTES.md "Session 31"). 0 = never.
    affine_min_side: int = 11
    # max_track_age where the refinement runs: anchored to its birth template, a track drifts less with age, and a
    # longer track sees more rotation. Measured, window alone (bench/NOTES.md "Session 22"), realistic corners
    # seeds 9 / 10: refined at 8 fx +1.48 / +2.56 %, at 12 -0.12 / +0.28 % (LK alone: 8 +2.79 / +1.24, 12 +1.03 /
    # +0.24). Its cost: turns at 1242x375 seeds 21 / 22, +0.62 / +0.79 % against LK's +0.15 / -0.31 (old patches
    # deform beyond affine on the S-curves: 0.8 px at age 11).
    affine_track_age: int = 12
    # Where refined: Shi-Tomasi's feature monitoring. Why: the window's focal bias comes from the few percent of
    # observations that are 0.3-4 px off (bench/NOTES.md "Session 25"); they pass the forward-backward and epipolar
    # checks but no longer look like their birth patch. A track ends at the keyframe where the misalignment that
    # its patch's NCC drop (after the affine fit with gain and offset) amounts to exceeds this many pixels at
    # `lk_reference_width`: delta = sqrt(2 (var_T (1 - NCC) - noise_var) / mean|grad T|^2), var_T and the gradient
    # energy of its birth template, noise_var the median var_T (1 - NCC) of tracks at their first refinement.
    # Why not a floor on the NCC: under noise a floor is a contrast test (an exact patch of std s correlates at
    # s^2 / (s^2 + noise^2)): 0.98 ended 58 % of the accurate low-contrast observations and kept the worst tail,
    # on high-contrast patches at NCC 0.974. Rank correlation with the true error: delta 0.56, 1 - NCC 0.23
    # (stand-in seed 33 with noise). Through the replays (bench/NOTES.md "Sessions 28-29"): odometry stand-ins,
    # median |fx| 0.71 % at the 0.95 floor, 0.27 % at 0.4 px (0.33 % at 0.3); turns with movers at 1242x375, seeds
    # 0-9, every fx within 0.75 % (0.95: seed 2 +1.30 %), cx within 3 px on 9 of 10 (seed 3 +3.24). Its cost: real
    # patches decorrelate beyond the noise, so real windows hold fewer tracks than at the 0.95 floor. 0 = not used.
    max_misalignment_px: float = 0.4
    # The older rule, where set: a refined track whose NCC with its birth template falls below this ends. 0 = not
    # used (the 0.95 of sessions 27-28 took the stand-ins' >= 1 px share from 10.8 to 5.4 %).
    min_template_ncc: float = 0.0
    # Each image is brought to one mean and contrast before tracking: LK assumes constant brightness, and real
    # cameras change exposure from frame to frame (a global gain is removed exactly).
    normalise: bool = True


def lk_params(config: TrackerConfig, width: int) -> dict:
    """cv2.calcOpticalFlowPyrLK keyword arguments for images `width` pixels wide (see TrackerConfig.lk_window_px)."""
    side = max(9, int(round(config.lk_window_px * width / config.lk_reference_width)) | 1)
    return dict(_LK, winSize=(side, side))


@dataclass
class WindowTracker:
    """Tracks over a sliding window of keyframes (the `window` newest). `add(kf, stamp, grey, mask)` per keyframe.

    A track id appears in consecutive keyframes only; an id in `rejected` failed an epipolar check and is never
    used (its earlier observations included)."""
    config: TrackerConfig = field(default_factory=TrackerConfig)
    window: int = 64
    frames: list[FrameTracks] = field(default_factory=list)
    rejected: set[int] = field(default_factory=set)
    _next_id: int = 0
    _prev_grey: np.ndarray | None = None
    _born: dict[int, int] = field(default_factory=dict)      # track -> serial number of the keyframe it began in
    _serial: int = 0                                          # keyframes added since the start
    lost_all: int = 0               # keyframes where no track survived from the previous one (window restarted)
    # Raw tracking pixels (N, 2) -> pinhole pixels, for a lens: the epipolar test needs straight-line geometry.
    # Why: on raw frames through k1 -0.28 the F-matrix RANSAC kept only tracks whose distortion happened to fit a
    # pinhole pair, and the window's focal came out +3 % from the truth (measured, synthetic turns, 640x192).
    undistort: Callable[[np.ndarray], np.ndarray] | None = None
    _template: dict[int, np.ndarray] = field(default_factory=dict)   # track -> (P,) its birth patch (affine only)
    _warp: dict[int, np.ndarray] = field(default_factory=dict)       # track -> (2, 2) its last linear warp
    # track -> (variance, mean squared gradient) of its birth template; the tracks not refined yet (delta rule)
    _tstats: dict[int, tuple[float, float]] = field(default_factory=dict)
    _unrefined: set[int] = field(default_factory=set)
    _noise_var: float | None = None     # var_T (1 - NCC) of an exactly tracked patch: the sensor noise's share

    def reset(self) -> None:
        self.frames.clear()
        self.rejected.clear()
        self._prev_grey = None
        self._born.clear()
        self._template.clear()
        self._warp.clear()
        self._tstats.clear()
        self._unrefined.clear()
        self._noise_var = None

    def affine(self, width: int) -> bool:
        """Whether tracks at this tracking width are refined against their birth templates."""
        side = lk_params(self.config, width)["winSize"][0]
        return self.config.affine_min_side > 0 and side >= self.config.affine_min_side

    def track_age(self, width: int) -> int:
        """Keyframes after which a track goes on under a new id, at this tracking width (0: no limit)."""
        return self.config.affine_track_age if self.affine(width) else self.config.max_track_age

    def add(self, kf: int, stamp: float, grey: np.ndarray, mask: np.ndarray | None = None) -> FrameTracks:
        """grey (h, w) uint8 at the tracking size; mask (h, w) bool/uint8 where corners may be (a lens circle)."""
        if self.config.normalise:
            grey = normalise_grey(grey)
        ids = np.zeros(0, np.int64)
        pts = np.zeros((0, 2), np.float32)
        prev = self.frames[-1] if self.frames else None
        if prev is not None and self._prev_grey is not None and self._prev_grey.shape == grey.shape and len(prev.ids):
            ids, pts = self._follow(prev, grey)
            if len(ids) == 0:           # a cut, a cover, a bump too large to follow: the window restarts here
                self.lost_all += 1
                self.frames.clear()
            else:
                if self.affine(grey.shape[1]):
                    pts, keep = self._refine(grey, ids, pts)
                    ids, pts = ids[keep], pts[keep]
                if self.track_age(grey.shape[1]) > 0:
                    ids = self._renew_old(ids, self.track_age(grey.shape[1]))
        n_old = len(ids)
        pts, ids = self._replenish(grey, pts, ids, mask)
        for t in ids[n_old:].tolist():
            self._born[t] = self._serial
        if self.affine(grey.shape[1]):
            self._keep_templates(grey, ids, pts)
        self._serial += 1
        ft = FrameTracks(kf, stamp, ids, pts)
        self.frames.append(ft)
        self._prev_grey = grey
        while len(self.frames) > self.window:
            self.frames.pop(0)
        if len(self._born) > 20 * self.config.max_corners:     # forget the births of dead tracks
            alive = set(ids.tolist())
            self._born = {t: b for t, b in self._born.items() if t in alive}
        if len(self.rejected) > 50_000:     # ids only grow: forget rejections older than the window
            alive = {int(i) for f in self.frames for i in f.ids}
            self.rejected &= alive
        return ft

    def _follow(self, prev: FrameTracks, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """LK + forward-backward + epipolar RANSAC from the previous keyframe -> surviving (ids, pts)."""
        cfg = self.config
        h, w = grey.shape
        lk = lk_params(cfg, w)
        p0 = prev.pts.reshape(-1, 1, 2)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(self._prev_grey, grey, p0, None, **lk)
        if p1 is None:
            return np.zeros(0, np.int64), np.zeros((0, 2), np.float32)
        pb, st2, _ = cv2.calcOpticalFlowPyrLK(grey, self._prev_grey, p1, None, **lk)
        p1 = p1.reshape(-1, 2)
        fb = np.linalg.norm(pb.reshape(-1, 2) - prev.pts, axis=1)
        ok = ((st1.reshape(-1) == 1) & (st2.reshape(-1) == 1) & (fb < cfg.fb_px)
              & (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1))
        ids, a, b = prev.ids[ok], prev.pts[ok], p1[ok]
        if len(ids) < cfg.min_pair_tracks:
            return np.zeros(0, np.int64), np.zeros((0, 2), np.float32)
        moved = np.linalg.norm(b - a, axis=1)
        if np.median(moved) > 0.5:          # a pair with no motion has no epipolar geometry to test against
            ua, ub = (a, b) if self.undistort is None else (self.undistort(a), self.undistort(b))
            F, inl = cv2.findFundamentalMat(np.float32(ua), np.float32(ub), cv2.FM_RANSAC, cfg.ransac_px, 0.999,
                                            2000)
            if F is not None and inl is not None and F.shape == (3, 3):
                bad = inl.reshape(-1) == 0
                self.rejected.update(int(i) for i in ids[bad])
                ids, b = ids[~bad], b[~bad]
        keep = np.array([int(i) not in self.rejected for i in ids], bool)
        return ids[keep], b[keep].astype(np.float32)

    def _refine(self, grey: np.ndarray, ids: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """LK's points (N, 2) of tracks `ids` -> (the same refined against each track's birth template, (N,) bool
        keep). A track without a template, or whose fit fails, keeps LK's point; a track whose patch no longer
        matches its birth template (`max_misalignment_px`, `min_template_ncc`) is ended here (keep False)."""
        keep = np.ones(len(ids), bool)
        have = np.array([int(t) in self._template for t in ids.tolist()], bool)
        if not have.any():
            return pts, keep
        side = lk_params(self.config, grey.shape[1])["winSize"][0]
        offsets = patch_offsets(side)
        sel = ids[have].tolist()
        T = np.stack([self._template[t] for t in sel])
        A = np.stack([self._warp[t] for t in sel])
        p, A, _ = refine_affine(grey, T, offsets, pts[have], A)
        pts = pts.copy()
        pts[have] = p
        for t, a in zip(sel, A):
            self._warp[t] = a
        cfg = self.config
        if cfg.max_misalignment_px <= 0 and cfg.min_template_ncc <= 0:
            return pts, keep
        n = template_ncc(grey, T, offsets, p, A).astype(np.float64)
        ok = n >= cfg.min_template_ncc
        if cfg.max_misalignment_px > 0:
            ok &= self._misalignment(sel, n) * cfg.lk_reference_width / grey.shape[1] <= cfg.max_misalignment_px
        keep[have] = ok
        return pts, keep

    def _misalignment(self, sel: list[int], n: np.ndarray) -> np.ndarray:
        """Tracks `sel` with refined NCC n (N,) -> (N,) the misalignment in tracking px that the NCC drop amounts to
        (TrackerConfig.max_misalignment_px). A misalignment d costs a patch about d^2 |grad T|^2 / 2 of dissimilarity
        variance var_T (1 - NCC), on top of the noise's, which is the same for every patch."""
        var = np.array([self._tstats[t][0] for t in sel])
        g2 = np.array([self._tstats[t][1] for t in sel])
        D = var * (1.0 - n)
        first = np.array([t in self._unrefined for t in sel], bool)
        self._unrefined.difference_update(sel)
        if first.sum() >= 20:           # one keyframe apart from birth: what is left is the noise (and blur)
            self._noise_var = float(np.median(D[first]))
        noise = self._noise_var if self._noise_var is not None else float(np.median(D))
        return np.sqrt(2.0 * np.maximum(0.0, D - noise) / np.maximum(g2, 1e-9))

    def _keep_templates(self, grey: np.ndarray, ids: np.ndarray, pts: np.ndarray) -> None:
        """Birth templates for the tracks that have none (new, or renewed under a new id), from this keyframe;
        those of ended tracks are dropped."""
        alive = set(ids.tolist())
        for d in (self._template, self._warp, self._tstats):
            for t in [t for t in d if t not in alive]:
                del d[t]
        self._unrefined &= alive
        new = np.array([int(t) not in self._template for t in ids.tolist()], bool)
        if not new.any():
            return
        side = lk_params(self.config, grey.shape[1])["winSize"][0]
        T = sample_templates(grey, pts[new], patch_offsets(side))
        gy, gx = np.gradient(T.reshape(-1, side, side).astype(np.float64), axis=(1, 2))
        g2 = (gx[:, 1:-1, 1:-1] ** 2 + gy[:, 1:-1, 1:-1] ** 2).mean((1, 2))     # interior: no one-sided edges
        for t, patch, v, g in zip(ids[new].tolist(), T, T.var(1).tolist(), g2.tolist()):
            self._template[t] = patch
            self._warp[t] = np.eye(2, dtype=np.float32)
            self._tstats[t] = (v, g)
            self._unrefined.add(t)

    def _renew_old(self, ids: np.ndarray, age: int) -> np.ndarray:
        """Track ids (N,) -> the same, with tracks `age` keyframes old or more given new ids (born now)."""
        old = np.array([self._serial - self._born.get(int(t), self._serial) >= age for t in ids.tolist()], bool)
        if not old.any():
            return ids
        ids = ids.copy()
        new = np.arange(self._next_id, self._next_id + int(old.sum()), dtype=np.int64)
        self._next_id += len(new)
        ids[old] = new
        for t in new.tolist():
            self._born[t] = self._serial
        return ids

    def _replenish(self, grey: np.ndarray, pts: np.ndarray, ids: np.ndarray, mask: np.ndarray | None
                   ) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.config
        need = cfg.max_corners - len(ids)
        if need < cfg.max_corners // 10:
            return pts, ids
        m = np.full(grey.shape, 255, np.uint8) if mask is None else (np.asarray(mask) > 0).astype(np.uint8) * 255
        r = max(1, int(round(cfg.min_distance_px)))
        for x, y in pts:
            cv2.circle(m, (int(round(x)), int(round(y))), r, 0, -1)
        new = cv2.goodFeaturesToTrack(grey, need, cfg.quality, cfg.min_distance_px, mask=m, blockSize=7)
        if new is None:
            return pts, ids
        new = new.reshape(-1, 2).astype(np.float32)
        new_ids = np.arange(self._next_id, self._next_id + len(new), dtype=np.int64)
        self._next_id += len(new)
        return np.concatenate([pts, new]), np.concatenate([ids, new_ids])

    def observations(self, keyframes: set[int] | None = None, min_obs: int = 3
                     ) -> dict[int, list[tuple[int, np.ndarray]]]:
        """track id -> [(index into self.frames, (2,) pixel), ...] for tracks with >= min_obs observations in the
        chosen keyframes (all in the window when None), rejected tracks excluded."""
        out: dict[int, list[tuple[int, np.ndarray]]] = {}
        for fi, f in enumerate(self.frames):
            if keyframes is not None and f.kf not in keyframes:
                continue
            for i, p in zip(f.ids.tolist(), f.pts):
                if i not in self.rejected:
                    out.setdefault(i, []).append((fi, p))
        return {i: o for i, o in out.items() if len(o) >= min_obs}

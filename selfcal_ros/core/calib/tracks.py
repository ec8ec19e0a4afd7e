"""Corner tracks that persist across keyframes: the geometric front end of the window estimator.

Why long tracks: a triplet sees one frame of rotation, a track kept over a turn sees tens of degrees, and that
rotation is what makes the focal length and the principal point observable (docs/DESIGN.md, "real video").
Each new keyframe:
- pyramidal LK from the previous keyframe, kept only where the backward flow returns within `fb_px`;
- fundamental-matrix RANSAC on the pair: a point that breaks the dominant (static-scene) epipolar geometry is an
  independently moving object, and its whole track is rejected;
- replenishment up to `max_corners`, away from the surviving tracks, at the full tracking resolution;
- a track older than `max_track_age` keyframes goes on under a new id (bounded KLT drift per landmark);
- when no track survives (a cut, a cover), the window restarts at that keyframe.
Images are normalised to one mean and contrast first (exposure changes).
Pure numpy + OpenCV; no torch, no ROS.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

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

    def reset(self) -> None:
        self.frames.clear()
        self.rejected.clear()
        self._prev_grey = None
        self._born.clear()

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
            elif self.config.max_track_age > 0:
                ids = self._renew_old(ids)
        n_old = len(ids)
        pts, ids = self._replenish(grey, pts, ids, mask)
        for t in ids[n_old:].tolist():
            self._born[t] = self._serial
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

    def _renew_old(self, ids: np.ndarray) -> np.ndarray:
        """Track ids (N,) -> the same, with tracks older than max_track_age given new ids (born now)."""
        old = np.array([self._serial - self._born.get(int(t), self._serial) >= self.config.max_track_age
                        for t in ids.tolist()], bool)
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

"""The affine refinement of KLT tracks against their birth templates (core/calib/affine_klt.py, tracks.py)."""
from __future__ import annotations

import cv2
import numpy as np

from selfcal_ros.core.calib.affine_klt import patch_offsets, refine_affine, sample_templates, template_ncc
from selfcal_ros.core.calib.tracks import TrackerConfig, WindowTracker, lk_params, normalise_grey


def _texture(seed: int, h: int = 375, w: int = 1242) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 2.0)
    return cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def _scaled_and_sheared(img: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """img warped by an 8 % scale, a shear and a shift about the centre -> (image, true points (N, 2), L (2, 2))."""
    L = np.array([[1.08, 0.05], [-0.02, 1.06]], np.float32)
    c = np.array([img.shape[1] / 2, img.shape[0] / 2], np.float32)
    M = np.concatenate([L, (c - L @ c + np.array([3.3, -2.7], np.float32))[:, None]], 1)
    return cv2.warpAffine(img, M, img.shape[::-1]), (pts @ L.T + M[:, 2]).astype(np.float32), L


def test_a_scaled_and_sheared_patch_is_found_where_lk_slides():
    img = _texture(0)
    rng = np.random.default_rng(1)
    pts = np.stack([rng.uniform(60, 1180, 300), rng.uniform(40, 330, 300)], 1).astype(np.float32)
    cur, true, L = _scaled_and_sheared(img, pts)
    lk, st, _ = cv2.calcOpticalFlowPyrLK(img, cur, pts.reshape(-1, 1, 2), None, winSize=(21, 21), maxLevel=3)
    lk = lk.reshape(-1, 2)
    off = patch_offsets(21)
    p, A, ok = refine_affine(cur, sample_templates(img, pts, off), off, lk, np.tile(np.eye(2, dtype=np.float32),
                                                                                      (len(pts), 1, 1)))
    lk_err = np.median(np.linalg.norm(lk - true, axis=1))
    err = np.linalg.norm(p - true, axis=1)
    assert ok.mean() > 0.8
    assert np.median(err[ok]) < 0.05 < lk_err, (np.median(err[ok]), lk_err)
    assert np.abs(np.median(A[ok], 0) - L).max() < 0.01          # the warp itself is recovered


def test_a_fit_to_the_wrong_patch_keeps_lks_point():
    img, other = _texture(0), _texture(7)
    pts = np.array([[300.0, 150.0], [800.0, 200.0], [600.0, 100.0]], np.float32)
    off = patch_offsets(21)
    start = pts + 0.4
    p, A, ok = refine_affine(img, sample_templates(other, pts, off), off, start,
                             np.tile(np.eye(2, dtype=np.float32), (3, 1, 1)))
    assert not ok.any()
    assert np.array_equal(p, start) and np.array_equal(A, np.tile(np.eye(2, dtype=np.float32), (3, 1, 1)))


def _true_errors(width: int, height: int, cfg: TrackerConfig, frames: int = 8) -> np.ndarray:
    """(M,) |tracked - true| px of the observations 4+ keyframes after their birth, WindowTracker over a
    synthetic corner (movers, noise, exposure), against the renderer's projection of each track's birth pixel."""
    from selfcal_ros.data.synthetic import generate

    seq = generate("corner", frames, 5, width, height, movers=3, noise=2.0, exposure=0.2)
    tr = WindowTracker(cfg, 64)
    K, Ki = seq.K, np.linalg.inv(seq.K)
    born: dict[int, tuple[int, np.ndarray]] = {}
    errs = []
    for i in range(frames):
        ft = tr.add(i, 0.1 * i, cv2.cvtColor(seq.images[i], cv2.COLOR_RGB2GRAY))
        for t, q in zip(ft.ids.tolist(), ft.pts):
            if t not in born:
                born[t] = (i, q.copy())
                continue
            j, p = born[t]
            if i - j < 4 or t in tr.rejected:
                continue
            d = seq.depth[j][int(round(p[1])), int(round(p[0]))]
            X = np.linalg.inv(seq.poses[i]) @ seq.poses[j] @ np.r_[(Ki @ np.r_[p, 1.0]) * d, 1.0]
            x = K @ X[:3]
            errs.append(np.linalg.norm(q - x[:2] / x[2]))
    assert len(errs) > 200
    return np.array(errs)


def _true_error(width: int, height: int, affine: bool) -> float:
    """The median of _true_errors with the default tracker (affine False: LK alone)."""
    cfg = TrackerConfig() if affine else TrackerConfig(affine_min_side=0)
    return float(np.median(_true_errors(width, height, cfg)))


def test_tracks_at_1242_px_are_refined_and_closer_to_the_truth():
    """Measured: 0.35 px with LK alone, 0.20 px refined (corner seed 5, 8 keyframes; 0.36 / 0.20 over 12). Birth
    points are goodFeaturesToTrack's integer pixels, so the true depth lookup is exact."""
    assert WindowTracker().affine(1242) and WindowTracker().track_age(1242) == TrackerConfig.affine_track_age
    lk, refined = _true_error(1242, 375, False), _true_error(1242, 375, True)
    assert refined < 0.7 * lk, (refined, lk)


def test_refinement_from_640_px_up_and_templates_only_for_live_tracks():
    """The refinement (and its monitoring) runs from an 11 px LK window up: 640 px wide (session 31: it makes cx
    observable there), not below it (480 px wide: a 9 px window, never measured)."""
    tr = WindowTracker()
    assert lk_params(tr.config, 640)["winSize"][0] == 11 and tr.affine(640)
    assert tr.track_age(640) == tr.config.affine_track_age
    assert not tr.affine(480) and tr.track_age(480) == tr.config.max_track_age
    img = _texture(3)
    tr.add(0, 0.0, img)
    alive = set(tr.frames[-1].ids.tolist())
    assert set(tr._template) == alive and all(t.shape == (21 * 21,) for t in tr._template.values())
    cur, _, _ = _scaled_and_sheared(normalise_grey(img), tr.frames[-1].pts)
    tr.add(1, 0.1, cur)
    assert set(tr._template) == set(tr.frames[-1].ids.tolist())
    tr.reset()
    assert not tr._template and not tr._warp


def test_template_ncc_is_one_for_the_same_patch_and_low_for_another():
    img, other = _texture(0), _texture(7)
    pts = np.array([[300.0, 150.0], [800.0, 200.0]], np.float32)
    off = patch_offsets(21)
    eye = np.tile(np.eye(2, dtype=np.float32), (2, 1, 1))
    same = template_ncc(img, 0.5 * sample_templates(img, pts, off) + 40.0, off, pts, eye)   # gain and offset apart
    assert np.all(same > 0.999), same
    assert np.all(template_ncc(img, sample_templates(other, pts, off), off, pts, eye) < 0.5)


OFF = TrackerConfig(min_template_ncc=0.0, max_misalignment_px=0.0)      # refinement without feature monitoring


def _survivors(cfg: TrackerConfig, frames: list[np.ndarray], split_x: float = 600.0) -> tuple[float, float]:
    """Share of the first keyframe's tracks left and right of split_x that are still alive after `frames`."""
    tr = WindowTracker(cfg, 64)
    f0 = tr.add(0, 0.0, frames[0])
    left = {t for t, x in zip(f0.ids.tolist(), f0.pts[:, 0]) if x < split_x - 20}
    right = {t for t, x in zip(f0.ids.tolist(), f0.pts[:, 0]) if x > split_x + 20}
    for k, im in enumerate(frames[1:], 1):
        ids = set(tr.add(k, 0.1 * k, im).ids.tolist())
    return len(left & ids) / len(left), len(right & ids) / len(right)


def _shifted(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    return cv2.warpAffine(img, np.float32([[1, 0, dx], [0, 1, dy]]), img.shape[::-1])


def test_a_track_whose_patch_stops_matching_its_birth_template_is_ended():
    """The image shifts by (0.6, 0.3) px, then by (1.3, -0.8) px with another texture blended in at 50 % on the
    right half. LK still follows most of the right half (the old texture is half the signal), but those patches
    correlate about 0.7 with their birth templates: with the monitoring they end there, without it they go on.
    The left half goes on either way."""
    img, other = _texture(0), _texture(7)
    cur = _shifted(img, 1.3, -0.8).astype(np.float32)
    blend = 0.5 * cur + 0.5 * _shifted(other, 1.3, -0.8).astype(np.float32)
    cur[:, 600:] = blend[:, 600:]
    frames = [img, _shifted(img, 0.6, 0.3), np.clip(cur, 0, 255).astype(np.uint8)]
    left0, right0 = _survivors(OFF, frames)
    left1, right1 = _survivors(TrackerConfig(), frames)
    assert right0 > 0.8 and right1 < 0.05, (right0, right1)
    assert left0 > 0.9 and left1 > 0.9, (left0, left1)


def test_the_misalignment_rule_keeps_accurate_low_contrast_tracks_that_an_ncc_floor_ends():
    """Left half at a quarter of the contrast (grey-level std 7), sensor noise (sigma 3) in every frame, pure
    shifts: every track is tracked right. An exact low-contrast patch correlates at about s^2 / (s^2 + noise^2)
    under noise, so the 0.95 floor ends the whole left half; the misalignment rule prices the drop in pixels after
    the noise's share (measured: 77 % of the left half kept, against none; the rest are patches whose little
    texture cannot certify their position to 0.4 px under that noise). The right half goes on under both."""
    img = _texture(0).astype(np.float32)
    img[:, :600] = 128 + 0.25 * (img[:, :600] - 128)
    rng = np.random.default_rng(3)
    frames = [np.clip(_shifted(img, 0.7 * k, -0.4 * k) + rng.normal(0, 3.0, img.shape), 0, 255).astype(np.uint8)
              for k in range(4)]
    floor = _survivors(TrackerConfig(max_corners=3000, max_misalignment_px=0.0, min_template_ncc=0.95), frames)
    delta = _survivors(TrackerConfig(max_corners=3000), frames)
    assert floor[0] < 0.2 and floor[1] > 0.9, floor
    assert delta[0] > 0.5 and delta[1] > 0.9, delta


def test_the_monitoring_cuts_the_tail_of_tracking_errors():
    """The observations 1 px or more off the truth (corner seed 5 at 1242x375, movers, noise, exposure): under
    half as many with the monitoring as without (measured: 4.8 % against 17.8 %; 0.3 px or more: 22 / 39 %; the
    0.95 NCC floor of sessions 27-28: 2.6 / 17 % with 13 % fewer observations kept). The tail, not the bulk, is
    what biases the window's focal (tracks.py)."""
    off = _true_errors(1242, 375, OFF)
    on = _true_errors(1242, 375, TrackerConfig())
    assert (on >= 1.0).mean() < 0.5 * (off >= 1.0).mean(), ((on >= 1.0).mean(), (off >= 1.0).mean())

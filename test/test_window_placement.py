"""Where the window bundle starts a new keyframe, and the tracker's LK window (core/calib/window_ba.py, tracks.py).

A keyframe that neither PnP nor the essential matrix can place (a fast turn: little translation for the rotation,
the old landmarks out of view) starts from the rotation fitted to its tracks' rays; one real case of the stall
that fixed (a synthetic corner with movers and noise at 1242x375) and one exact case of the fit. A keyframe placed
this round lends no view to a new landmark until a solve has placed it. A warm window that fits far worse than the
round before is solved again from scratch."""
from __future__ import annotations

import math
import sys
from pathlib import Path

import cv2
import numpy as np

from selfcal_ros.core.calib.tracks import FrameTracks, TrackerConfig, WindowTracker, lk_params
from selfcal_ros.core.calib.window_ba import WindowBundle, WindowConfig
from selfcal_ros.core.calib.window_estimator import Evidence
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.data.synthetic import generate

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from fast_turn_probe import fast_turn  # noqa: E402


def _pose(yaw_deg: float, t: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(yaw_deg), 0.0]))[0]
    T[:3, 3] = t
    return T


def _project(K: np.ndarray, T_world_cam: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(N, 3) world points -> (N, 2) float32 pixels in the camera at T_world_cam."""
    q = ((X - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]) @ K.T
    return (q[:, :2] / q[:, 2:3]).astype(np.float32)


def test_a_keyframe_without_pnp_or_essential_starts_from_its_rays_rotation():
    """Keyframes 0 and 1 are posed (a 0.5 m step); keyframe 2 turned 6 deg about y and moved another 0.5 m. Its
    rays' rotation and the previous step's translation give its start: the rotation within 0.2 deg (measured
    0.056: the step's parallax, 20-80 m away, is what a rotation-only fit cannot absorb; the predecessor's pose
    was 6 deg off), the position where constant velocity puts it. Six tracks 40 px off do not move the fit."""
    rng = np.random.default_rng(0)
    cam = PinholeCamera(1242, 375, 720.0, 720.0, 610.0, 180.0)
    K = cam.K
    ba = WindowBundle(cam)
    ba.poses = {0: _pose(0.0, (0, 0, 0)), 1: _pose(3.0, (0, 0, 0.5))}
    truth = _pose(9.0, (0, 0, 1.0))
    X = np.c_[rng.uniform(-30, 30, 300), rng.uniform(-3, 3, 300), rng.uniform(20, 80, 300)]
    X = X @ ba.poses[1][:3, :3].T + ba.poses[1][:3, 3]      # in front of keyframe 1

    def seen(T: np.ndarray) -> np.ndarray:
        return _project(K, T, X)

    ids = np.arange(300)
    b_pts = seen(truth)
    b_pts[:6] += 40.0                                      # six tracks that do not fit
    a, b = FrameTracks(1, 0.1, ids, seen(ba.poses[1])), FrameTracks(2, 0.2, ids, b_pts)
    Tb = ba._rotation_step(a, b, K, set())
    R_err = cv2.Rodrigues(Tb[:3, :3].T @ truth[:3, :3])[0]
    assert np.degrees(np.linalg.norm(R_err)) < 0.2
    step = np.linalg.inv(ba.poses[0]) @ ba.poses[1]
    assert np.allclose(Tb[:3, 3], (ba.poses[1] @ step)[:3, 3])
    assert ba._rotation_step(a, FrameTracks(2, 0.2, ids[:10], b_pts[:10]), K, set()) is None   # too few to fit


def test_a_fast_turn_with_movers_leaves_its_start_focal_and_lands_near_the_truth():
    """The first 24 frames of a synthetic corner (seed 6, 1242x375) with 3 moving cars, 2 grey levels of noise and
    +-20 % exposure, from fx +10 % and cx -12.2 px. Keyframes 8-10 have too few landmarks for PnP and too little
    translation for the essential matrix. Started at their predecessor's pose, the window's cost began each round
    at ~10^4 and K stayed at its start, +10.00 %, for every round of the clip (d411102^). From the rays' rotation
    every round's solve converges and K leaves its start. The last round's warm solve then ran to fx +19.62 % with
    a 0.53 % sigma on the AMD EPYC of session 31 (variance factor 0.087 against 0.019 the round before; +2.30 % on
    session 29's Intel Xeon): solved again from scratch (WindowConfig.restart_variance_ratio), it ends at
    fx +1.62 %, variance factor 0.018 (measured, bench/fast_turn_probe.py, session 32)."""
    truth, start, outcomes = fast_turn()             # bench/fast_turn_probe.py prints the same rounds
    rounds = [r for r in outcomes if isinstance(r, Evidence)]
    assert len(rounds) == 4
    assert all(r.result.variance_factor < 1.0 for r in rounds), [r.result.variance_factor for r in rounds]
    assert max(abs(r.candidate.fx / start.fx - 1) for r in rounds) > 0.01, [r.candidate for r in rounds]
    assert abs(rounds[-1].candidate.fx / truth.fx - 1) < 0.03, rounds[-1].candidate


def test_the_lk_window_covers_the_same_angle_at_any_width():
    """21 px at KITTI's 1242 px width, 11 px at 640 (measured there: 0.23 px of drift a pair against 0.51 px with
    21 px, bench/NOTES.md session 15), odd, never below 9."""
    cfg = TrackerConfig()
    sides = {w: lk_params(cfg, w)["winSize"][0] for w in (320, 640, 1242, 1920)}
    assert sides == {320: 9, 640: 11, 1242: 21, 1920: 33}


def test_a_keyframe_posed_this_round_triangulates_nothing_until_a_solve_has_placed_it():
    """Keyframes 0-2 were solved in an earlier round; keyframe 3 is new (no landmarks yet, so the essential matrix
    with keyframe 2 starts it). Tracks seen in all four become landmarks from the solved keyframes alone; tracks
    born in keyframe 2 (seen in 2 and 3) wait: their only other view is the new keyframe, whose start pose no solve
    has checked. Why: on a synthetic corner with movers at 1242x375 (seed 5), near points triangulated from a new
    keyframe's PnP start sat at twice their depth, held that keyframe 0.8 deg and 6 % of the window off, and the
    calibration steps then walked fx +11 % in one round. Once keyframe 3 has been solved (its pose kept), the
    waiting tracks are triangulated."""
    rng = np.random.default_rng(1)
    cam = PinholeCamera(1242, 375, 720.0, 720.0, 610.0, 180.0)
    K = cam.K
    poses = [_pose(2.0 * i, (1.0 * i, 0.0, 0.3 * i)) for i in range(4)]      # sideways: parallax everywhere
    X = np.c_[rng.uniform(-15, 15, 200), rng.uniform(-2, 2, 200), rng.uniform(10, 30, 200)]

    old, young = np.arange(100), np.arange(100, 200)       # tracks of keyframes 0-3, and born in keyframe 2
    frames = [FrameTracks(i, 0.1 * i, old if i < 2 else np.r_[old, young],
                          _project(K, poses[i], X[:100] if i < 2 else X)) for i in range(4)]
    tracker = WindowTracker()
    tracker.frames = frames
    ba = WindowBundle(cam)
    ba.poses = {i: poses[i].copy() for i in range(3)}
    nan_depth = lambda kf, p: np.full(len(p), np.nan)      # noqa: E731 (only the window's first pair uses it)
    ba._place(tracker, nan_depth, {0, 1, 2, 3})
    assert 3 in ba.poses and np.allclose(ba.poses[3][:3, 3], poses[3][:3, 3], atol=1e-3)     # its start
    assert set(ba.points) == set(old.tolist())
    ba._place(tracker, nan_depth, {0, 1, 2, 3})             # keyframe 3 is now one of the window's solved poses
    assert set(ba.points) == set(range(200))


def test_a_warm_window_in_a_far_worse_basin_is_solved_again_from_scratch():
    """Exact tracks of a 30-frame turn (0.3 px noise), solved once; then every keyframe's stored pose is turned
    25 deg off about a random axis, as if placed by a wrong chain. The warm solve from there fits far worse than
    the round before (the control, restart off: more than twice its variance factor); the bundle then solves the
    window from scratch at the round's start K and keeps that fit, which is as good as the first round's."""
    from test_window import _exact_tracks, _far_depth

    seq = generate("turns", 30, 0, 640, 192)
    K = seq.K
    start = PinholeCamera(640, 192, 1.05 * K[0, 0], 1.05 * K[1, 1], K[0, 2], K[1, 2])
    rng = np.random.default_rng(3)
    tracks = _exact_tracks(seq, 0.3, rng)
    train = {f.kf for f in tracks.frames}
    turns = [cv2.Rodrigues(a / np.linalg.norm(a) * np.radians(25.0))[0] for a in rng.normal(size=(len(train), 3))]
    out = {}
    for ratio in (math.inf, WindowConfig().restart_variance_ratio):
        ba = WindowBundle(start, WindowConfig(restart_variance_ratio=ratio))
        tr = WindowTracker(tracks.config, tracks.window, list(tracks.frames), set())
        first = ba.solve(tr, _far_depth(seq), train)
        assert first.ok and not first.restarted, first.reason
        for kf, R in zip(sorted(ba.poses)[1:], turns):
            ba.poses[kf][:3, :3] = R @ ba.poses[kf][:3, :3]
        out[ratio] = (first, ba.solve(tr, _far_depth(seq), train))
    first, warm = out[math.inf]
    assert warm.ok and not warm.restarted and warm.variance_factor > 2.0 * first.variance_factor, warm
    first, again = out[WindowConfig().restart_variance_ratio]
    assert again.ok and again.restarted, again
    assert again.variance_factor < 1.5 * first.variance_factor, (again.variance_factor, first.variance_factor)

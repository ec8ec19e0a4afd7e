"""The window on real straight-road frames: its solve never buys cost by putting landmarks behind the cameras that
see them, and the rotation it reports is the rotation the frames saw.

GTSAM's GeneralSFMFactor2 (the calibration a variable) scores an observation of a landmark behind its camera 0. On
the shared real KITTI frames, with K held at the truth and a round every 4 keyframes, LM used that: in the third
round every landmark ended behind the first seven keyframes, 95 of 763 observations still fit, and the rest of the
tracks were rejected for good. With that fixed, the bundle's own yaw on the same frames ranged over 4.8-6.5 deg
(forward motion: yaw trades with sideways translation), while the pairwise essential matrices chain to < 0.6 deg.
"""
from __future__ import annotations

import glob

import cv2
import gtsam
import numpy as np
import pytest
import torch
from gtsam.symbol_shorthand import L, X

from conftest import SHARED_KITTI
from selfcal_ros.core.calib.window_ba import Cheirality, _optimize
from selfcal_ros.core.calib.window_estimator import NoEvidence, WindowEstimator
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.keyframes import Keyframe


def test_cheirality_counts_observations_behind_their_camera():
    values = gtsam.Values()
    values.insert(X(0), gtsam.Pose3())                                             # looks along +z
    values.insert(X(1), gtsam.Pose3(gtsam.Rot3.Ry(np.pi), gtsam.Point3(0, 0, 10)))   # turned around at z = 10
    values.insert(L(0), gtsam.Point3(0, 0, 5))        # in front of both
    values.insert(L(1), gtsam.Point3(0, 0, -5))       # behind x0, in front of x1
    count = Cheirality(np.array([0, 1, 0, 1]), np.array([0, 0, 1, 1]))
    assert count.size == 4 and count(values) == 1


def test_an_iteration_that_puts_points_behind_their_cameras_is_undone():
    """LM moves a landmark toward its observation; a count that says every step put observations behind their
    cameras (more than the start's plus 0.1 %, at least 3) has each undone, with more damping, until LM gives up
    at the values before the first such step."""
    cal = gtsam.Cal3_S2(500, 500, 0, 320, 240)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    for k, x in enumerate((0.0, 0.3)):
        graph.add(gtsam.GeneralSFMFactor2Cal3_S2(gtsam.Point2(400, 240), noise, X(k), L(0), gtsam.symbol("k", 0)))
        graph.add(gtsam.PriorFactorPose3(X(k), gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(x, 0, 0)),
                                         gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
        values.insert(X(k), gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(x, 0, 0)))
    graph.add(gtsam.PriorFactorCal3_S2(gtsam.symbol("k", 0), cal, gtsam.noiseModel.Isotropic.Sigma(5, 1e-6)))
    values.insert(gtsam.symbol("k", 0), cal)
    values.insert(L(0), gtsam.Point3(0.0, 0.0, 5.0))

    class Folds:            # 0 behind at the start, 10 after any move
        size = 2

        def __call__(self, v: gtsam.Values) -> int:
            return 0 if np.allclose(v.atPoint3(L(0)), [0.0, 0.0, 5.0]) else 10

    free = _optimize(graph, values, 10)
    assert not np.allclose(free.atPoint3(L(0)), [0.0, 0.0, 5.0])           # LM does move the point
    kept = _optimize(graph, values, 10, behind=Folds())
    np.testing.assert_allclose(kept.atPoint3(L(0)), [0.0, 0.0, 5.0])
    assert graph.error(kept) > graph.error(free)


def test_real_kitti_window_with_the_true_k_keeps_its_tracks():
    files = sorted(glob.glob(str(SHARED_KITTI / "2011_09_26" / "*" / "image_02" / "data" / "*.png")))[:20]
    if len(files) < 20:
        pytest.skip(f"shared KITTI frames not found under {SHARED_KITTI}")
    truth = PinholeCamera(1242, 375, 721.5377, 721.5377, 609.5593, 172.8540)
    est = WindowEstimator()
    depth = lambda x: torch.full((len(x), 1, x.shape[2], x.shape[3]), 15.0)   # only the first pair's scale
    landmarks, lost, seen = [], set(), set()
    for i, f in enumerate(files):
        rgb = cv2.cvtColor(cv2.imread(f), cv2.COLOR_BGR2RGB)
        net = torch.from_numpy(cv2.resize(rgb, (320, 96))).permute(2, 0, 1).float() / 255
        est.push(Keyframe(i, 0.1 * i, net, grey=cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)))
        if i < 4 or i % 4 != 3:
            continue
        ev = est.run_round(truth, depth, ())              # K held: only the trajectory and the points are solved
        assert not isinstance(ev, NoEvidence), (i, ev.reason)
        r = ev.result
        assert r.rms_px < 1.5, (i, r)
        assert max(r.rotation_range_deg.values()) < 1.0, (i, r.rotation_range_deg)   # a straight road
        landmarks.append(r.landmarks)
        lost |= seen - set(est.bundle.points)
        seen = set(est.bundle.points)
    # The window grows (20 keyframes in a 64 window): no round lost a landmark (a fold drops them by the hundred)
    # but those the epipolar check rejected later, which takes a track's earlier observations with it (measured:
    # 23 of 163 between the first two rounds, cars that RANSAC caught once they had moved).
    assert lost <= est.tracker.rejected, (landmarks, len(lost - est.tracker.rejected))
    assert landmarks[-1] > landmarks[0], landmarks
    behind = Cheirality(*map(np.array, zip(*[(f.kf, int(t)) for f in est.tracker.frames if f.kf in est.bundle.poses
                                             and not est.is_held(f.kf) for t in f.ids if int(t) in est.bundle.points
                                             and int(t) not in est.tracker.rejected])))
    state = gtsam.Values()
    for kf in set(behind.kf.tolist()):
        state.insert(X(kf), gtsam.Pose3(est.bundle.poses[kf]))
    for t in set(behind.tid.tolist()):
        state.insert(L(t), gtsam.Point3(*est.bundle.points[t]))
    assert behind(state) <= 0.001 * behind.size, (behind(state), behind.size)


def test_a_pair_without_shared_tracks_takes_the_bundles_rotation_in_the_chain():
    """The window's rotation chains pairwise rotations; a pair that shares no tracks (the tracker restarted) takes
    the bundle's relative rotation, so a gap cannot cut a turn out of the window's rotation. Keyframes 0 and 1
    share 80 exact tracks of a 3 deg yaw; keyframe 2's tracks are all new."""
    from selfcal_ros.core.calib.tracks import FrameTracks, WindowTracker
    from selfcal_ros.core.calib.window_ba import WindowBundle, rotation_stats

    def yaw(deg: float) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(deg), 0.0]))[0]
        return T

    cam = PinholeCamera(640, 192, 400, 400, 320, 96)
    K = cam.K
    rng = np.random.default_rng(0)
    world = np.column_stack([rng.uniform(-6, 6, 80), rng.uniform(-1.5, 1.5, 80), rng.uniform(8, 30, 80)])

    def seen_from(T_world_cam: np.ndarray) -> np.ndarray:
        p = (world - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]          # camera frame
        return (p[:, :2] / p[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]).astype(np.float32)

    T1 = yaw(3.0)
    T1[:3, 3] = [0.0, 0.0, 0.5]
    ids = np.arange(80, dtype=np.int64)
    tracker = WindowTracker()
    tracker.frames = [FrameTracks(0, 0.0, ids, seen_from(np.eye(4))), FrameTracks(1, 0.1, ids, seen_from(T1)),
                      FrameTracks(2, 0.2, ids + 1000, seen_from(T1))]
    ba = WindowBundle(cam)
    ba.poses.update({0: yaw(0.0), 1: yaw(4.0), 2: yaw(10.0)})        # the bundle's: 4 then 6 deg
    ba._pair_orientations(tracker, K)
    stats = rotation_stats(ba._pair_chain([0, 1, 2]))[0]
    # 3 from the tracks (the essential matrix of a 0.5 m forward step reads 3.09 even on exact pixels) + 6 from
    # the bundle; a gap cutting the turn would give 3, the bundle alone 10
    assert stats["yaw"] == pytest.approx(9.0, abs=0.15), stats

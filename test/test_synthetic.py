"""Synthetic sequences: geometric consistency (warp with true depth/pose/K), motion rates, determinism, outputs."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from conftest import run_cli
from selfcal_ros.data import synthetic
from selfcal_ros.data.bags import INFO_TOPIC, TRUTH_TOPIC, read_camera_info, read_frames
from selfcal_ros.data.kitti import load_drive
from selfcal_ros.data.motion import make_trajectory
from selfcal_ros.data.synthetic import default_K, generate


def warp_error(seq: synthetic.SyntheticSequence, t: int, K: np.ndarray) -> float:
    """Mean |frame t warped into t+1 - frame t+1| (RGB in [0, 1]) over pixels visible in both frames.

    Inverse warp: each pixel of t+1 is back-projected with its rendered depth, moved by T_t_(t+1), projected with
    K and sampled (bilinear) from frame t. Occluded pixels (depth at the sample != the point's depth) and pixels
    leaving the image are excluded."""
    H, W = seq.height, seq.width
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pix = np.stack([u, v, np.ones_like(u)]).reshape(3, -1)
    X = np.linalg.inv(K) @ pix * seq.depth[t + 1].reshape(1, -1)
    T = seq.relative_pose(t + 1, t)
    Xs = T[:3, :3] @ X + T[:3, 3:4]
    p = K @ Xs
    us = (p[0] / p[2]).reshape(H, W).astype(np.float32)
    vs = (p[1] / p[2]).reshape(H, W).astype(np.float32)
    warped = cv2.remap(seq.images[t], us, vs, cv2.INTER_LINEAR).astype(np.float32) / 255
    d_src = cv2.remap(seq.depth[t], us, vs, cv2.INTER_NEAREST)
    z = Xs[2].reshape(H, W)
    valid = (us > 0) & (us < W - 1) & (vs > 0) & (vs < H - 1) & (np.abs(d_src - z) < 0.05 * z)
    assert valid.mean() > 0.8
    err = np.abs(warped - seq.images[t + 1].astype(np.float32) / 255).mean(-1)
    return float(err[valid].mean())


@pytest.fixture(scope="module")
def turns() -> synthetic.SyntheticSequence:
    return generate("turns", frames=5, seed=3)


def test_true_warp_matches_and_5pct_K_error_is_clearly_worse(turns):
    K = turns.K
    true = np.mean([warp_error(turns, t, K) for t in range(4)])
    off = np.mean([warp_error(turns, t, np.diag([1.05, 1.05, 1.0]) @ K) for t in range(4)])   # fx fy cx cy +5 %
    assert true < 0.02, true
    assert off > 2.0 * true, (true, off)
    # Focal length alone (principal point right) must show too: yaw makes fx observable.
    f_only = np.mean([warp_error(turns, t, K * np.array([[1.05, 1, 1], [1, 1.05, 1], [1, 1, 1]])) for t in range(4)])
    assert f_only > true * 1.05, (true, f_only)


def test_depth_finite_bounded_and_scene_textured_everywhere(turns):
    d = turns.depth
    assert np.isfinite(d).all() and d.min() > 1.0 and d.max() <= 90.0 + 1e-3
    # Texture everywhere: nearly every 16x16 block has visible intensity variation (no flat sky, no flat walls).
    g = turns.images[0].astype(np.float32).mean(-1)
    H, W = g.shape
    blocks = g[:H // 16 * 16, :W // 16 * 16].reshape(H // 16, 16, W // 16, 16).std(axis=(1, 3))
    assert (blocks > 2.0).mean() > 0.97, (blocks > 2.0).mean()


def _euler(R: np.ndarray) -> tuple[float, float, float]:
    """Inverse of R = Ry(yaw) Rx(pitch) Rz(roll) -> degrees."""
    pitch = np.arcsin(-R[1, 2])
    yaw = np.arctan2(R[0, 2], R[2, 2])
    roll = np.arctan2(R[1, 0], R[1, 1])
    return tuple(np.degrees([yaw, pitch, roll]))


def test_turns_yaw_pitch_roll_rates_in_range_and_oscillating():
    poses, labels = make_trajectory("turns", 200, np.random.default_rng(0), pitch_roll=0.3)
    e = np.array([_euler(T[:3, :3]) for T in poses])
    rates = np.diff(e, axis=0)
    assert np.all((np.abs(rates[:, 0]) >= 0.5) & (np.abs(rates[:, 0]) <= 1.0))
    assert (rates[:, 0] > 0).any() and (rates[:, 0] < 0).any()              # S-curves, both directions
    for k in (1, 2):                                                          # pitch, roll
        assert np.all(np.abs(rates[:, k]) <= 0.3 + 1e-9) and np.abs(rates[:, k]).mean() > 0.15
        assert np.abs(e[:, k]).max() < 1.0                                    # oscillates, does not drift
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert np.all((step > 0.8) & (step < 1.2))                                # ~1 m/frame = 10 m/s
    assert np.abs(poses[:, 0, 3]).max() < 4.0                                 # stays on its road
    yaw_only, _ = make_trajectory("turns", 50, np.random.default_rng(0), pitch_roll=0.0)
    e0 = np.array([_euler(T[:3, :3]) for T in yaw_only])
    assert np.abs(e0[:, 1:]).max() < 1e-9


def test_stationary_has_zero_motion_and_straight_is_pure_translation():
    seq = generate("stationary", frames=3, seed=1, width=64, height=32)
    for i in range(1, 3):
        np.testing.assert_allclose(seq.relative_pose(i - 1, i), np.eye(4), atol=1e-12)
    st = generate("straight", frames=4, seed=1, width=64, height=32)
    for i in range(1, 4):
        T = st.relative_pose(i - 1, i)
        np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-12)
        assert abs(T[0, 3]) < 1e-12 and abs(T[1, 3]) < 1e-12 and -1.2 < T[2, 3] < -0.8


def test_mixed_contains_all_three_motions():
    poses, labels = make_trajectory("mixed", 60, np.random.default_rng(5))
    assert set(labels) == {"turns", "straight", "stationary"}
    for i in range(1, 60):
        rel = np.linalg.inv(poses[i - 1]) @ poses[i]
        moved = np.linalg.norm(rel[:3, 3])
        turned = np.degrees(np.arccos(np.clip((np.trace(rel[:3, :3]) - 1) / 2, -1, 1)))
        if labels[i] == "stationary":
            assert np.array_equal(poses[i], poses[i - 1])
        elif labels[i] == "straight":
            assert moved > 0.5 and turned < 1e-6
        else:
            assert turned >= 0.5


def test_same_seed_identical_bytes_other_seed_differs():
    a = generate("mixed", frames=3, seed=7, width=96, height=48)
    synthetic._layout.cache_clear()                   # rebuild scene and textures from scratch
    synthetic._atlas.cache_clear()
    b = generate("mixed", frames=3, seed=7, width=96, height=48)
    assert a.images.tobytes() == b.images.tobytes() and a.depth.tobytes() == b.depth.tobytes()
    assert a.poses.tobytes() == b.poses.tobytes()
    # A longer sequence (a longer street) with the same seed starts with the same frames.
    short = generate("turns", frames=3, seed=7, width=96, height=48)
    long = generate("turns", frames=80, seed=7, width=96, height=48)
    assert long.images[:3].tobytes() == short.images.tobytes()
    c = generate("mixed", frames=3, seed=8, width=96, height=48)
    assert a.images.tobytes() != c.images.tobytes()


def test_default_K_and_nominal_error():
    K = default_K(640, 192)
    np.testing.assert_allclose([K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
                               [721.5377 * 640 / 1242, 721.5377 * 192 / 375, 609.5593 * 640 / 1242,
                                172.8540 * 192 / 375])
    seq = generate("stationary", frames=1, seed=4, width=64, height=32, nominal_error=0.05)
    ratio = np.array([seq.K_nominal[i, j] / seq.K[i, j] for i, j in ((0, 0), (1, 1), (0, 2), (1, 2))])
    # focal error on fx and fy alike (the pixel aspect is kept), principal point a fifth of it
    np.testing.assert_allclose(np.abs(ratio - 1), [0.05, 0.05, 0.01, 0.01], rtol=1e-9)
    assert ratio[0] == pytest.approx(ratio[1])
    assert np.allclose(generate("stationary", 1, 4, 64, 32).K_nominal, seq.K)


def test_synth_cli_bag_and_kitti_layout(tmp_path):
    bag = tmp_path / "s.mcap"
    r = run_cli("synth", str(bag), "--frames", "4", "--width", "80", "--height", "40", "--motion", "straight",
                "--fx", "50", "--nominal-error", "0.1", "--storage", "sqlite3")
    assert r.returncode == 0, r.stderr
    frames = list(read_frames(bag))
    assert len(frames) == 4 and frames[0].image.shape == (40, 80, 3) and frames[0].encoding == "rgb8"
    assert np.isclose(frames[1].stamp - frames[0].stamp, 0.1)
    truth, nominal = read_camera_info(bag, TRUTH_TOPIC), read_camera_info(bag, INFO_TOPIC)
    assert truth["k"][0] == 50.0 and abs(abs(nominal["k"][0] / 50.0 - 1) - 0.1) < 1e-9
    expected = generate("straight", 4, 0, 80, 40, fx=50.0)
    assert all(np.array_equal(f.image, im) for f, im in zip(frames, expected.images))

    root = tmp_path / "kitti"
    r = run_cli("synth", str(root), "--format", "kitti", "--frames", "3", "--width", "80", "--height", "40",
                "--seed", "12")
    assert r.returncode == 0, r.stderr
    drive = load_drive(root / "2020_09_13" / "2020_09_13_drive_0012_sync", camera=2)
    seq = generate("turns", 3, 12, 80, 40)
    np.testing.assert_allclose(drive.K, seq.K, rtol=1e-9)
    assert len(drive) == 3 and np.all(np.diff(drive.stamps_ns) == 100_000_000)
    assert np.array_equal(next(drive.images()), seq.images[0])
    np.testing.assert_array_equal(np.load(drive.path / "depth_02" / "data" / "0000000001.npy"), seq.depth[1])
    png = cv2.imread(str(drive.path / "proj_depth" / "groundtruth" / "image_02" / "0000000001.png"),
                     cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and np.abs(png / 256.0 - seq.depth[1]).max() < 0.01
    poses = np.loadtxt(drive.path / "poses.txt").reshape(-1, 3, 4)
    np.testing.assert_allclose(poses, seq.poses[:, :3], atol=1e-8)


def test_synth_cli_bad_arguments_give_one_line(tmp_path):
    r = run_cli("synth", str(tmp_path / "x.mcap"), "--frames", "0")
    assert r.returncode == 2 and "frames" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "exists.mcap").mkdir()
    r = run_cli("synth", str(tmp_path / "exists.mcap"), "--frames", "1", "--width", "16", "--height", "16")
    assert r.returncode == 2 and "exists" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1

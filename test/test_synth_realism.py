"""Synthetic realism options (issue 15): movers, sensor noise, exposure drift, motion blur; all off by default."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from conftest import run_cli
from selfcal_ros.data.bags import TRUTH_TOPIC, read_camera_info, read_frames
from selfcal_ros.data.camerainfo import KITTI_K
from selfcal_ros.data.synthetic import (EXPOSURE_STEP_FRAMES, SyntheticRenderer, blur_kernel, camera_effects,
                                        default_K, exposure_gain, generate)

W, H = 320, 96


def test_options_off_leave_output_byte_identical():
    plain = generate("turns", 3, 5, W, H)
    zero = generate("turns", 3, 5, W, H, movers=0, noise=0.0, exposure=0.0, blur=0.0)
    assert plain.images.tobytes() == zero.images.tobytes() and plain.depth.tobytes() == zero.depth.tobytes()
    # ... and both are exactly what the street renderer draws (no effect pass touched them).
    r = SyntheticRenderer("turns", 3, 5, W, H)
    assert r.movers is None and r.renderer.movers is None
    img, dep = r.renderer.render(r.poses[2], 0.2)
    assert np.array_equal(img, plain.images[2]) and np.array_equal(dep, plain.depth[2])
    assert camera_effects(img, 5, 2) is img


def _stationary(**kw) -> SyntheticRenderer:
    return SyntheticRenderer("stationary", 61, 1, W, H, pitch_roll=0.0, **kw)


def _mover_faces(r: SyntheticRenderer, time_s: float) -> list[tuple[np.ndarray, float]]:
    """(pixel mask (H, W), z) of each mover's camera-facing face (z = its box_min z, > 1 m ahead) at time_s, seen
    from the stationary camera at the world origin; a 1 px margin inside the face's edges."""
    bmin, bmax = r.movers.boxes_at(time_s)
    K = r.K
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    out = []
    for lo, hi in zip(bmin.astype(np.float64), bmax.astype(np.float64)):
        z = lo[2]
        if z < 1.0:
            continue
        x, y = (u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z
        mx, my = z / K[0, 0], z / K[1, 1]                      # 1 px at that depth
        out.append(((x > lo[0] + mx) & (x < hi[0] - mx) & (y > lo[1] + my) & (y < hi[1] - my), float(z)))
    return out


def test_movers_move_and_their_depth_is_the_box():
    r, r0 = _stationary(movers=2), _stationary()
    assert np.array_equal(r.poses[0], r.poses[10])
    assert np.array_equal(r0.render(0)[1], r0.render(10)[1])                  # static scene: depth does not change
    (img_a, dep_a), (img_b, dep_b) = r.render(0), r.render(10)
    changed = np.abs(dep_a - dep_b) > 0.1
    assert changed.mean() > 0.005, changed.mean()
    # Lighting drifts by a few % in 1 s; where a car came or went the pixels change far more than that.
    diff = np.abs(img_a.astype(int) - img_b.astype(int)).mean(-1)
    assert np.median(diff[changed]) > 3 * np.median(diff[~changed]) + 5
    # Constant velocity along the street, one lane with the camera and one oncoming, 5-12 m/s.
    speed = (r.movers.boxes_at(0.3)[0] - r.movers.boxes_at(0.2)[0]) / 0.1
    np.testing.assert_allclose(speed[:, :2], 0, atol=1e-3)
    assert speed[0, 2] > 4.9 and speed[1, 2] < -4.9 and np.all(np.abs(speed[:, 2]) < 12.1)
    for i in (0, 10):
        _, dep = r.render(i)
        _, dep0 = r0.render(i)
        faces = _mover_faces(r, i / 10)
        assert sum(m.sum() for m, _ in faces) > 50
        for mask, z in faces:
            free = mask & (dep0 > z + 0.01)         # nothing static in front of the face
            np.testing.assert_allclose(dep[free], z, rtol=1e-4)


def test_movers_render_in_a_fisheye_too():
    a = generate("stationary", 1, 1, 160, 120, camera_model="ucm", movers=2)
    b = generate("stationary", 1, 1, 160, 120, camera_model="ucm")
    assert (np.abs(a.depth - b.depth) > 0.1).mean() > 0.005
    assert np.array_equal(a.images[0][~a.valid], b.images[0][~b.valid])      # black outside the image circle


def test_noise_has_the_requested_std_and_is_seeded_per_frame():
    sigma = 4.0
    r, r0 = _stationary(noise=sigma), _stationary()
    clean = r0.render(3)[0].astype(int)
    noisy = r.render(3)[0].astype(int)
    d = (noisy - clean)[(clean > 20) & (clean < 235)]                        # no clipping at 0 / 255
    # Rounding to integers adds 1/12 grey level^2 of variance.
    assert abs(d.std() - np.sqrt(sigma ** 2 + 1 / 12)) < 0.1 and abs(d.mean()) < 0.1, (d.std(), d.mean())
    assert np.array_equal(_stationary(noise=sigma).render(3)[0], r.render(3)[0])    # random access, same bytes
    clean4 = r0.render(4)[0].astype(int)
    both = (clean > 20) & (clean < 235) & (clean4 > 20) & (clean4 < 235)
    n3, n4 = (noisy - clean)[both], (r.render(4)[0] - clean4)[both]
    assert abs(np.corrcoef(n3, n4)[0, 1]) < 0.05                             # fresh noise every frame


def test_exposure_gain_bounded_smooth_with_steps():
    amp = 0.3
    g = np.array([exposure_gain(2, i, amp) for i in range(400)])
    assert np.all(np.abs(g - 1) <= amp + 1e-12) and np.ptp(g) > amp
    step = np.abs(np.diff(g))
    at_boundary = (np.arange(1, 400) % EXPOSURE_STEP_FRAMES) == 0
    assert step[~at_boundary].max() < 0.125 * amp                             # smooth drift between blocks
    assert step[at_boundary].max() > 0.2 * amp                                # and a few real steps
    r = SyntheticRenderer("stationary", 61, 2, W, H, pitch_roll=0.0, exposure=amp)
    r0 = SyntheticRenderer("stationary", 61, 2, W, H, pitch_roll=0.0)
    ratios = []
    for i in (0, 15, 30, 45, 60):
        clean = r0.render(i)[0].astype(np.float64)
        ok = clean < 255 / (1 + amp) - 1                                      # no saturation at any gain
        ratio = r.render(i)[0][ok].mean() / clean[ok].mean()
        assert abs(ratio - g[i]) < 0.01, (i, ratio, g[i])
        ratios.append(ratio)
    assert np.ptp(ratios) > 0.05


def test_blur_lowers_high_frequencies_along_its_direction():
    k = blur_kernel(3, (1.0, 0.0))
    assert k.shape[0] == k.shape[1] and k.shape[0] % 2 == 1 and np.isclose(k.sum(), 1)
    c = k.shape[0] // 2
    assert np.isclose(k[c].sum(), 1) and np.count_nonzero(k[c]) in (3, 4, 5)  # one row, ~3 px long
    np.testing.assert_allclose(blur_kernel(3, (0.0, 1.0)), k.T, atol=1e-7)
    clean = _stationary().render(0)[0].astype(np.float64).mean(-1)
    blurred = _stationary(blur=4).render(0)[0].astype(np.float64).mean(-1)   # stationary: horizontal
    assert cv2.Laplacian(blurred, cv2.CV_64F).var() < 0.4 * cv2.Laplacian(clean, cv2.CV_64F).var()
    # Directional: horizontal differences drop far more than vertical ones (which average over a few texels).
    gx, gy = (np.abs(np.diff(blurred, axis=a)).mean() / np.abs(np.diff(clean, axis=a)).mean() for a in (1, 0))
    assert gx < 0.6 and gy > 0.8 and gy - gx > 0.25, (gx, gy)
    # Turns: along the yaw flow, i.e. mostly horizontal.
    du, dv = SyntheticRenderer("turns", 3, 0, W, H).blur_direction(1)
    assert abs(du) > 2 * abs(dv) > 0


def test_kitti_size_default_K_is_P_rect_02():
    np.testing.assert_allclose(default_K(1242, 375), KITTI_K, rtol=0, atol=1e-12)
    np.testing.assert_allclose(SyntheticRenderer("turns", 1, 0, 1242, 375).K, KITTI_K, atol=1e-12)


def test_synth_cli_realism_options_write_a_bag(tmp_path):
    bag = tmp_path / "r.mcap"
    opts = ["--movers", "2", "--noise", "2", "--exposure", "0.2", "--blur", "3"]
    r = run_cli("synth", str(bag), *opts, "--width", "1242", "--height", "375", "--frames", "3")
    assert r.returncode == 0, r.stderr
    assert "movers 2, noise 2, exposure 0.2, blur 3" in r.stdout
    frames = list(read_frames(bag))
    assert len(frames) == 3 and frames[0].image.shape == (375, 1242, 3)
    np.testing.assert_allclose(np.reshape(read_camera_info(bag, TRUTH_TOPIC)["k"], (3, 3)), KITTI_K, atol=1e-9)
    expected = SyntheticRenderer("turns", 3, 0, 1242, 375, movers=2, noise=2, exposure=0.2, blur=3)
    assert np.array_equal(frames[2].image, expected.render(2)[0])


@pytest.mark.parametrize("option", ["--movers", "--noise", "--exposure", "--blur"])
def test_synth_cli_refuses_negative_values(tmp_path, option):
    out = tmp_path / "x.mcap"
    r = run_cli("synth", str(out), option, "-1", "--frames", "1", "--width", "16", "--height", "16")
    assert r.returncode == 2 and option[2:] in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not out.exists()

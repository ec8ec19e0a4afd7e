"""Lens distortion (core/cameras/distorted.py): CameraInfo D read and refused, points undistorted and distorted as OpenCV
does, the published P checked against cv2.undistortPoints / cv2.projectPoints, and the synthetic renderer's
distorted frames consistent with their pinhole twins."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.cameras.distorted import LensDistortion
from selfcal_ros.data.synthetic import generate
from selfcal_ros.errors import UserError

K = np.array([[360.0, 0.0, 320.0], [0.0, 358.0, 97.0], [0.0, 0.0, 1.0]])
PLUMB = {"distortion_model": "plumb_bob", "d": [-0.28, 0.07, 2e-4, -1e-4, 0.0]}
RATIONAL = {"distortion_model": "rational_polynomial", "d": [-0.3, 0.09, 1e-4, 2e-4, -0.01, 0.02, 0.01, 0.001]}


def _grid(w: int = 640, h: int = 192, step: int = 16) -> np.ndarray:
    u, v = np.meshgrid(np.arange(0, w, step, dtype=np.float64), np.arange(0, h, step, dtype=np.float64))
    return np.stack([u.ravel(), v.ravel()], 1)


@pytest.mark.parametrize("info", [PLUMB, RATIONAL], ids=["plumb_bob", "rational_polynomial"])
def test_undistort_then_distort_is_the_identity_to_a_micro_pixel(info):
    lens = LensDistortion.from_camera_info(info)
    raw = _grid()
    und = lens.undistort(raw, K)
    assert np.abs(und - raw).max() > 5.0                       # the lens does move the corners
    assert np.abs(lens.distort(und, K) - raw).max() < 1e-6
    # the same as OpenCV's own projection of the undistorted rays
    x = np.linalg.solve(K, np.c_[und, np.ones(len(und))].T).T
    cv_raw, _ = cv2.projectPoints(x.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, np.array(info["d"]))
    assert np.abs(cv_raw.reshape(-1, 2) - raw).max() < 1e-6


def test_camera_info_distortion_is_read_and_bad_models_are_refused_in_one_line():
    assert LensDistortion.from_camera_info({"distortion_model": "plumb_bob", "d": [0.0] * 5}) is None
    assert LensDistortion.from_camera_info({"distortion_model": "plumb_bob", "d": []}) is None
    lens = LensDistortion.from_camera_info(PLUMB)
    assert lens.model == "plumb_bob" and lens.coeffs == tuple(PLUMB["d"])
    for bad, words in (({"distortion_model": "fov", "d": [0.9]}, "not supported"),
                       ({"distortion_model": "plumb_bob", "d": [-0.2, 0.1]}, "needs 5"),
                       ({"distortion_model": "rational_polynomial", "d": [0.1] * 5}, "needs 8"),
                       ({"distortion_model": "plumb_bob", "d": [float("nan")] * 5}, "finite")):
        with pytest.raises(UserError, match=words) as e:
            LensDistortion.from_camera_info(bad)
        assert "\n" not in str(e.value)


def test_published_camera_info_pairs_K_with_the_held_D_and_P_is_the_rectified_K():
    """What the node publishes for a plumb_bob camera: K learned, D the nominal's, R = I and P = [K | 0], i.e. the
    rectified image is the undistorted image with the same K. Checked against OpenCV: rectifying raw pixels with
    (K, D, R, P) gives the undistorted pinhole pixels, and projecting those rays through (K, D) gives the raw back."""
    cam = PinholeCamera(640, 192, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    info = cam.to_camera_info(d=PLUMB["d"], distortion_model="plumb_bob")
    assert info["d"] == PLUMB["d"] and info["distortion_model"] == "plumb_bob"
    P = np.array(info["p"]).reshape(3, 4)
    R = np.array(info["r"]).reshape(3, 3)
    assert np.allclose(P[:, :3], K) and np.allclose(P[:, 3], 0) and np.allclose(R, np.eye(3))
    raw = _grid()
    rect = cv2.undistortPoints(raw.reshape(-1, 1, 2), np.array(info["k"]).reshape(3, 3), np.array(info["d"]), R,
                               P[:, :3], criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))
    lens = LensDistortion.from_camera_info(info)
    assert np.abs(rect.reshape(-1, 2) - lens.undistort(raw, K)).max() < 1e-9
    rays = np.linalg.solve(P[:, :3], np.c_[rect.reshape(-1, 2), np.ones(len(raw))].T).T
    back, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, np.array(info["d"]))
    assert np.abs(back.reshape(-1, 2) - raw).max() < 1e-6


def test_a_distorted_synthetic_frame_is_its_pinhole_twin_seen_through_the_lens():
    """Frame 3 of turns rendered with k1 -0.28, k2 0.07: sampling the pinhole render at the undistorted position of
    every raw pixel gives the distorted render (up to interpolation), the depth follows the same rays, and the
    bag's camera_info (nominal and truth) carries the D."""
    plain = generate("turns", 4, 0, 640, 192)
    bent = generate("turns", 4, 0, 640, 192, distortion=LensDistortion("plumb_bob", (-0.28, 0.07, 0.0, 0.0, 0.0)))
    lens = bent.distortion
    und = lens.undistort(_grid(640, 192, 1), plain.K).astype(np.float32)
    mx, my = und[:, 0].reshape(192, 640), und[:, 1].reshape(192, 640)
    inside = (mx > 2) & (mx < 637) & (my > 2) & (my < 189)
    resampled = cv2.remap(plain.images[3], mx, my, cv2.INTER_LINEAR).astype(np.float32)
    diff = np.abs(resampled - bent.images[3].astype(np.float32)).mean(axis=2)[inside]
    assert np.median(diff) < 4.0, np.median(diff)
    assert np.median(np.abs(plain.images[3].astype(np.float32) - bent.images[3].astype(np.float32))) > 4.0
    for nominal in (True, False):
        info = bent.camera_info(nominal=nominal)
        assert info["distortion_model"] == "plumb_bob" and info["d"] == [-0.28, 0.07, 0.0, 0.0, 0.0]


def test_exact_tracks_through_a_lens_give_back_the_true_K_only_when_the_lens_is_modelled():
    """The window bundle with the lens inside every projection (Cal3DS2, D held): exact tracks through k1 -0.28,
    k2 0.07 from fx +15 %, cx -12, cy +4 px come back to the truth; the same raw tracks solved as a pinhole (the
    lens ignored) do not (measured: fx +0.002 % after 2 rounds, against +97 % after one round of 8 iterations)."""
    from selfcal_ros.core.calib.tracks import FrameTracks, WindowTracker
    from selfcal_ros.core.calib.window_ba import CalKind, WindowBundle, WindowConfig
    from test_window import _exact_tracks

    seq = generate("turns", 30, 0, 640, 192)
    K = seq.K
    start = PinholeCamera(640, 192, 1.15 * K[0, 0], 1.15 * K[1, 1], K[0, 2] - 12, K[1, 2] + 4)
    lens = LensDistortion("plumb_bob", (-0.28, 0.07, 0.0, 0.0, 0.0))
    raw = WindowTracker(window=64)
    for f in _exact_tracks(seq, 0.0, np.random.default_rng(0)).frames:
        raw.frames.append(FrameTracks(f.kf, f.stamp, f.ids, lens.distort(f.pts, K).astype(np.float32)))

    def solve(kind: CalKind, rounds: int, iterations: int) -> PinholeCamera:
        ba = WindowBundle(start, WindowConfig(iterations=iterations), kind=kind)
        for _ in range(rounds):
            r = ba.solve(raw, lambda kf, pts: np.full(len(pts), 15.0), {f.kf for f in raw.frames})
            assert r.ok, r.reason
        return r.camera

    c = solve(CalKind(lens), 2, 40)
    assert abs(c.fx / K[0, 0] - 1) < 1e-3 and abs(c.cx - K[0, 2]) < 0.2 and abs(c.cy - K[1, 2]) < 0.2, c
    c = solve(CalKind(), 1, 8)
    assert abs(c.fx / K[0, 0] - 1) > 0.2, c


KITTI_RAW_D = [-0.3691481, 0.1968681, 0.001353473, 0.0005677587, -0.06770705]   # calib_cam_to_cam D_02


@pytest.mark.parametrize("info, rounds, tol", [
    ({"distortion_model": "plumb_bob", "d": KITTI_RAW_D}, 6, 5e-3),
    (RATIONAL, 4, 5e-4)], ids=["kitti_k3", "rational_polynomial"])
def test_exact_tracks_through_a_k3_or_rational_lens_give_back_the_true_K(info, rounds, tol):
    """Lenses Cal3DS2 cannot hold: KITTI's raw camera 2 D (k3 -0.068) and an 8-coefficient rational lens. The
    window holds their two-term stand-in and adds the remainder per observation; from fx +15 %, cx -12, cy +4 px
    the rounds converge to the truth. Measured, fx after rounds 1-6: KITTI's lens +6.5 / +3.2 / +1.6 / +0.77 /
    +0.38 / +0.19 % (fitted to 1.05 x the rim: +7.5 / +4.2 / +2.5 / +1.5 / +0.87 / +0.52 %); the rational lens
    +1.3 / +0.33 / +0.08 / +0.02 %."""
    from selfcal_ros.core.calib.tracks import FrameTracks, WindowTracker
    from selfcal_ros.core.calib.window_ba import CalKind, WindowBundle, WindowConfig
    from test_window import _exact_tracks

    seq = generate("turns", 30, 0, 640, 192)
    K = seq.K
    start = PinholeCamera(640, 192, 1.15 * K[0, 0], 1.15 * K[1, 1], K[0, 2] - 12, K[1, 2] + 4)
    lens = LensDistortion.from_camera_info(info)
    raw = WindowTracker(window=64)
    for f in _exact_tracks(seq, 0.0, np.random.default_rng(0)).frames:
        raw.frames.append(FrameTracks(f.kf, f.stamp, f.ids, lens.distort(f.pts, K).astype(np.float32)))
    ba = WindowBundle(start, WindowConfig(iterations=40), kind=CalKind.fitted(lens, False, start))
    for _ in range(rounds):
        r = ba.solve(raw, lambda kf, pts: np.full(len(pts), 15.0), {f.kf for f in raw.frames})
        assert r.ok, r.reason
    c = r.camera
    assert abs(c.fx / K[0, 0] - 1) < tol and abs(c.cx - K[0, 2]) < 400 * tol and abs(c.cy - K[1, 2]) < 400 * tol, c


def test_the_stand_in_is_fitted_past_the_rim_but_never_past_the_lens_fold():
    """A solve from a wrong focal sees the tracks at other radii than the start K says, so a k3 lens' two-term
    stand-in is fitted out to 1.5 x the rim radius at the start; but not past the radius where the lens folds
    over (KITTI's raw lens: r x factor(r^2) peaks at r = 1.21, and beyond it the polynomial is no lens)."""
    from selfcal_ros.core.calib.window_ba import LENS_FIT_MARGIN, CalKind
    from selfcal_ros.core.cameras.distorted import rim_radius

    kitti = LensDistortion("plumb_bob", tuple(KITTI_RAW_D))
    fold = kitti.fold_radius()
    g = lambda r: r * kitti.radial(r * r)
    assert 1.2 < fold < 1.22 and g(fold - 0.01) < g(fold) > g(fold + 0.01), fold
    assert LensDistortion("plumb_bob", (-0.28, 0.07, 0.0, 0.0, 0.0)).fold_radius() == 3.0    # never folds
    long = PinholeCamera(640, 192, 1.3 * 0.69 * 640, 1.3 * 0.69 * 640, 319.5, 95.5)   # a start 30 % long
    assert CalKind.fitted(kitti, False, long).r_max == pytest.approx(LENS_FIT_MARGIN * rim_radius(long, kitti))
    true = PinholeCamera(640, 192, 0.69 * 640, 0.69 * 640, 319.5, 95.5)     # KITTI raw's focal-to-width ratio
    assert LENS_FIT_MARGIN * rim_radius(true, kitti) > fold and CalKind.fitted(kitti, False, true).r_max == fold
    assert CalKind.fitted(None, False, true).lens is None


def test_replay_of_a_distorted_bag_with_D_held_recalibrates_K(tmp_path):
    """Raw frames through a k1 -0.28, k2 0.07 lens (turns, seed 0, 45 frames, 640x192), the nominal's focal 15 %
    off, its principal point and D the true ones. Measured: fx +0.76 % (session 7, before the pair test ran on
    undistorted tracks: +1.57 %), cx and cy held; seeds 0-4 and 1242x375 in bench/results/distortion.json (fx
    −0.23..+1.31 %, session 20; +0.22..+0.64 % in session 18). The same bag with D left out of the camera_info (the
    old behaviour) publishes nothing (the window finds K unobservable, 1-sigma 5 %). The report says which D goes
    out with the K, and an estimator that would ignore the lens is refused."""
    from conftest import run_cli
    from selfcal_ros.data.synthetic import write_bag
    from test_window import _never_worse, _params, _replay

    lens = LensDistortion("plumb_bob", (-0.28, 0.07, 0.0, 0.0, 0.0))
    seq = generate("turns", 45, 0, 640, 192, distortion=lens)
    seq.K_nominal = seq.K.copy()
    seq.K_nominal[0, 0] *= 1.15
    seq.K_nominal[1, 1] *= 1.15
    bag = write_bag(seq, tmp_path / "d.mcap")
    r = _replay(bag, tmp_path, _params(tmp_path))
    e = r["error"]
    assert r["distortion"] == {"model": "plumb_bob", "d": list(lens.coeffs)}
    assert abs(e["fx_pct"]) < 1.0 and abs(e["fy_pct"]) < 1.0, r["final"]
    assert abs(e["cx_px"]) < 2.0 and abs(e["cy_px"]) < 2.0, r["final"]
    _never_worse(r)
    # An estimator that would ignore the lens is refused in one line, not run biased.
    params = tmp_path / "photometric.yaml"
    doc = yaml.safe_load(_params(tmp_path).read_text())
    doc["recalibrator"]["ros__parameters"]["estimator"] = "photometric"
    params.write_text(yaml.safe_dump(doc))
    out = run_cli("replay", str(bag), "--report", str(tmp_path / "p.json"), "-q", "--device", "cpu", "--params",
                  str(params))
    assert out.returncode != 0 and "only estimator window" in out.stderr and "Traceback" not in out.stderr


def test_synth_cli_writes_the_lens_into_both_camera_infos_and_refuses_coefficients_without_it(tmp_path):
    from conftest import run_cli
    from selfcal_ros.data.bags import INFO_TOPIC, TRUTH_TOPIC, read_camera_info

    bag = tmp_path / "d.mcap"
    out = run_cli("synth", str(bag), "--frames", "3", "--distortion", "plumb_bob", "--k1", "-0.28", "--k2", "0.07")
    assert out.returncode == 0 and "plumb_bob D -0.28 0.07 0 0 0" in out.stdout, out.stderr
    for topic in (INFO_TOPIC, TRUTH_TOPIC):
        info = read_camera_info(bag, topic)
        assert info["distortion_model"] == "plumb_bob" and info["d"] == [-0.28, 0.07, 0.0, 0.0, 0.0]
    out = run_cli("synth", str(tmp_path / "e.mcap"), "--frames", "3", "--k1", "-0.28")
    assert out.returncode != 0 and "need --distortion plumb_bob" in out.stderr and "Traceback" not in out.stderr

"""Sparse three-view bundle adjustment (core/bundle.py): analytic Jacobians, recovery of K from tracked corners,
robustness to noise and outliers, the uncertainty it reports, and the calibrator's bundle estimator end to end."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from selfcal_ros.core.bundle import Tracks, _residuals, bundle_adjust
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.pose_init import pnp_inliers

W, H = 640, 192
K_TRUE = np.array([[370.0, 0.0, 318.0], [0.0, 368.0, 92.0], [0.0, 0.0, 1.0]])
P_TRUE = np.array([370.0, 368.0, 318.0, 92.0])       # fx, fy, cx, cy


def cam(K: np.ndarray) -> PinholeCamera:
    return PinholeCamera.from_K(K, W, H)


def _pose(yaw_deg: float, pitch_deg: float, forward: float) -> tuple[np.ndarray, np.ndarray]:
    R = cv2.Rodrigues(np.radians([pitch_deg, yaw_deg, 0.0]).reshape(3, 1))[0]
    return R, np.array([0.02, 0.0, -forward])


def scene(K0: np.ndarray, triplets: int = 12, yaw_deg: float = 1.0, pitch_deg: float = 0.3, noise_px: float = 0.0,
          outliers: float = 0.0, depth_noise: float = 0.1, seed: int = 0) -> list[Tracks]:
    """Corners seen by the true camera from three poses per triplet; poses start from PnP at K0 with the noisy
    depth prior, as the calibrator starts them."""
    rng = np.random.default_rng(seed)
    out = []
    for j in range(triplets):
        p = np.stack([rng.uniform(5, W - 5, 300), rng.uniform(5, H - 5, 300)], 1)
        z = rng.uniform(4.0, 40.0, 300)
        X = (np.linalg.solve(K_TRUE, np.stack([p[:, 0], p[:, 1], np.ones(300)])) * z).T
        sign = 1 if j % 2 else -1      # left and right turns
        qs, keep = [], np.ones(300, bool)
        for s, (yaw, fwd) in enumerate(((-sign * yaw_deg, -0.8), (sign * yaw_deg, 0.8))):
            R, t = _pose(yaw, pitch_deg * (1 if s else -1), fwd)
            Y = X @ R.T + t
            q = (Y @ K_TRUE.T)[:, :2] / Y[:, 2:3]
            keep &= (Y[:, 2] > 0.5) & (q[:, 0] > 0) & (q[:, 0] < W) & (q[:, 1] > 0) & (q[:, 1] < H)
            q = q + rng.normal(0.0, noise_px, q.shape) if noise_px else q
            bad = rng.uniform(size=len(q)) < outliers
            q[bad] += rng.uniform(-15, 15, (int(bad.sum()), 2))
            qs.append(q)
        p, z, q = p[keep], z[keep], np.stack([qq[keep] for qq in qs])
        z_prior = z * np.exp(rng.normal(0.0, depth_noise, len(z)))
        X0 = (np.linalg.solve(K0, np.stack([p[:, 0], p[:, 1], np.ones(len(p))])) * z_prior).T
        R0, t0, inl = np.empty((2, 3, 3)), np.empty((2, 3)), np.ones(len(p), bool)
        for s in range(2):      # as track_triplet: PnP at K0, its inliers in both neighbours are kept
            rvec, t0[s], mask = pnp_inliers(X0, q[s], K0, threshold_px=2.0)
            R0[s] = cv2.Rodrigues(rvec)[0]
            inl &= mask
        lz = np.log(z_prior[inl])
        out.append(Tracks(p[inl], q[:, inl], lz, R0, t0, lz.copy()))
    return out


def wrong_K() -> np.ndarray:
    K0 = K_TRUE.copy()
    K0[0, 0] *= 1.12
    K0[1, 1] *= 1.12
    K0[0, 2] += 9.0
    K0[1, 2] -= 4.0
    return K0


def test_jacobians_match_finite_differences():
    tr = scene(K_TRUE, triplets=1, noise_px=0.5)[0]
    args = (tr, P_TRUE, tr.R, tr.t, tr.log_depth)
    r0, _, Ja, Jm, Jk = _residuals(*args, jac=True)
    eps = 1e-6
    for i in range(12):                            # left-multiplied rotation updates, then translations
        R, t = tr.R.copy(), tr.t.copy()
        s, k = divmod(i, 6)
        if k < 3:
            d = np.zeros(3)
            d[k] = eps
            R[s] = cv2.Rodrigues(d.reshape(3, 1))[0] @ R[s]
        else:
            t[s, k - 3] += eps
        r1 = _residuals(tr, P_TRUE, R, t, tr.log_depth, jac=False)[0]
        np.testing.assert_allclose((r1 - r0) / eps, Jm[:, :, i], atol=2e-3, rtol=1e-4)
    lz = tr.log_depth + eps
    np.testing.assert_allclose((_residuals(tr, P_TRUE, tr.R, tr.t, lz, jac=False)[0] - r0) / eps, Ja,
                               atol=2e-3, rtol=1e-4)
    for i in range(4):
        params = P_TRUE.copy()
        params[i] += eps
        r1 = _residuals(tr, params, tr.R, tr.t, tr.log_depth, jac=False)[0]
        np.testing.assert_allclose((r1 - r0) / eps, Jk[:, :, i], atol=2e-3, rtol=1e-4)


def test_recovers_K_exactly_from_exact_tracks():
    K0 = wrong_K()
    fit = bundle_adjust(scene(K0, depth_noise=0.0), cam(K0), ("fx", "fy", "cx", "cy"), aspect_tie=True, iterations=30)
    np.testing.assert_allclose(fit.K, K_TRUE, rtol=1e-7, atol=1e-6)
    assert fit.iterations > 0 and fit.rotation_deg[1] == pytest.approx(1.0, abs=0.05)


def test_a_noisy_depth_prior_barely_moves_K():
    """The prior only fixes scale and unobserved depths: 10 % per-corner depth noise costs ~0.1 % of fx (the
    photometric estimator, for comparison, lost 3-8 % to it with a free pose, DESIGN.md)."""
    K0 = wrong_K()
    fit = bundle_adjust(scene(K0, depth_noise=0.1), cam(K0), ("fx", "fy", "cx", "cy"), aspect_tie=True, iterations=30)
    assert abs(fit.K[0, 0] / K_TRUE[0, 0] - 1) < 2e-3
    assert abs(fit.K[0, 2] - K_TRUE[0, 2]) < 0.1 and abs(fit.K[1, 2] - K_TRUE[1, 2]) < 0.1


def test_noise_and_outliers_stay_within_the_reported_uncertainty():
    """0.1 px tracking noise and 10 % gross outliers (15 px): the error stays within 3 of the reported sigmas,
    and those are small enough for the gate (1-sigma of fx < 3 %)."""
    K0 = wrong_K()
    fit = bundle_adjust(scene(K0, noise_px=0.1, outliers=0.1), cam(K0), ("fx", "cx", "cy"), iterations=30)
    assert 0.0 < fit.std["f"] < 0.03
    assert abs(fit.K[0, 0] / K_TRUE[0, 0] - 1) < 3 * fit.std["f"]
    assert abs(fit.K[0, 2] - K_TRUE[0, 2]) < 3 * fit.std["cx"]
    assert abs(fit.K[1, 2] - K_TRUE[1, 2]) < 3 * fit.std["cy"]
    assert fit.K[1, 1] / fit.K[0, 0] == pytest.approx(K0[1, 1] / K0[0, 0])     # the aspect tie holds


def test_forward_motion_reports_the_focal_length_as_unknown():
    """Pure forward translation says nothing about f (DESIGN.md observability): the adjustment must say so."""
    K0 = wrong_K()
    turning = bundle_adjust(scene(K0, noise_px=0.1), cam(K0), ("fx",), iterations=20)
    straight = bundle_adjust(scene(K0, yaw_deg=0.0, pitch_deg=0.0, noise_px=0.1), cam(K0), ("fx",), iterations=20)
    assert turning.std["f"] < 0.03
    assert straight.std["f"] > 10 * turning.std["f"]     # measured 0.55 against 0.015


def test_calibrator_bundle_estimator_on_rendered_turns():
    """The calibrator's per-triplet bundle estimator (the fisheye default; `estimator: bundle` for a pinhole) on
    rendered 640x192 turns with the true depth as prior (random nets: the depth net is replaced, and the bundle
    frees the poses): fx within 1 %, cx within 3 px, cy within 4 px (a
    29 deg tall image observes cy less well). 30 frames; measured fx -0.57 %, cx -1.4 px, cy +3.1 px on the Intel
    machine of sessions 1-12, and fx -0.63 %, cx -2.48 px, cy +2.44 px on an AMD EPYC (session 13): the same
    code and packages, other floating-point paths in the BLAS and OpenCV kernels."""
    import torch

    from selfcal_ros.core.calibrator import CalibratorConfig, OnlineCalibrator
    from selfcal_ros.core.cameras.pinhole import PinholeCamera
    from selfcal_ros.core.model import ModelConfig, SelfCalModel
    from selfcal_ros.data.synthetic import generate

    torch.manual_seed(0)
    seq = generate("turns", frames=30, seed=0, width=W, height=H, nominal_error=0.15)
    cal = OnlineCalibrator(SelfCalModel(ModelConfig(width=160, height=64)),
                           PinholeCamera.from_K(seq.K_nominal, W, H),
                           CalibratorConfig(net_width=320, net_height=96, estimator="bundle"))
    assert cal.estimator == "bundle"
    ests = []
    for i in range(len(seq.images)):
        if cal.add_frame(float(seq.stamps[i]), seq.images[i], depth=seq.depth[i]) and cal.ready():
            ests.append(cal.run_round())
    ests += [cal.run_round() for _ in range(4)]
    truth = PinholeCamera.from_K(seq.K, W, H)
    assert any(e.accepted for e in ests), [e.reason for e in ests]
    pub = cal.published
    assert abs(pub.fx / truth.fx - 1) < 0.01 and abs(pub.fy / truth.fy - 1) < 0.01
    assert abs(pub.cx - truth.cx) < 3.0 and abs(pub.cy - truth.cy) < 4.0


def fisheye_scene(truth, triplets: int = 10, depth_noise: float = 0.1, pose_noise_deg: float = 0.5,
                  seed: int = 0) -> list[Tracks]:
    """Corners seen by a fisheye `truth` camera from three poses per triplet. The adjustment starts from poses
    off the truth by `pose_noise_deg` (about a random axis) and 5 % in translation, as a PnP start would be."""
    from selfcal_ros.core.bundle_fisheye import _project
    from selfcal_ros.core.cameras.base import model_rays as unit_rays

    rng = np.random.default_rng(seed)
    params = truth.tensor()[0].numpy()
    out = []
    for j in range(triplets):
        p = np.stack([rng.uniform(0, truth.width, 400), rng.uniform(0, truth.height, 400)], 1)
        rays, ok = unit_rays(truth.camera_model, params, p)
        rays = np.where(ok[:, None], rays, [0.0, 0.0, 1.0])
        rng_m = rng.uniform(3.0, 30.0, len(p))
        X = rays * rng_m[:, None]
        sign = 1 if j % 2 else -1
        Rs, ts, qs = [], [], []
        for s, (yaw, fwd) in enumerate(((-sign * 2.0, -0.8), (sign * 2.0, 0.8))):
            R, t = _pose(yaw, 0.5 * (1 if s else -1), fwd)
            q, valid = _project(truth.camera_model, params, X @ R.T + t)
            ok &= valid & (q[:, 0] >= 0) & (q[:, 0] < truth.width) & (q[:, 1] >= 0) & (q[:, 1] < truth.height)
            Rs.append(R)
            ts.append(t)
            qs.append(q)
        prior = np.log(rng_m[ok]) + rng.normal(0.0, depth_noise, int(ok.sum()))
        R0, t0 = [], []
        for R, t in zip(Rs, ts):
            axis = rng.normal(size=3)
            dR = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(pose_noise_deg))[0]
            R0.append(dR @ R)
            t0.append(t * (1.0 + rng.normal(0.0, 0.05, 3)))
        out.append(Tracks(p[ok], np.stack([q[ok] for q in qs]), prior, np.stack(R0), np.stack(t0), prior.copy()))
    return out


@pytest.mark.parametrize("model", ["ucm", "eucm", "ds"])
def test_fisheye_bundle_recovers_the_focal_length_and_principal_point(model):
    """Through the camera model (forward-difference Jacobians): exact corners of a 190 deg lens, the nominal 10 %
    off in focal length and a few pixels in the principal point, the shape held at its true value (the
    calibrator's default): fx within 0.1 %, cx, cy within 0.1 px. With the shape free too, the exact data still
    pin everything (the shape within 0.01)."""
    from selfcal_ros.core.cameras.fisheye import FisheyeCamera

    truth = FisheyeCamera.default(model, 640, 480)
    v = truth.as_dict()
    start = FisheyeCamera.from_dict(model, 640, 480, {**v, "fx": v["fx"] * 1.1, "fy": v["fy"] * 1.1,
                                                      "cx": v["cx"] + 5.0, "cy": v["cy"] - 3.0}, truth.fov_deg)
    fit = bundle_adjust(fisheye_scene(truth, depth_noise=0.0), start, ("fx", "fy", "cx", "cy"),
                        iterations=20).camera.as_dict()
    assert fit["fx"] / v["fx"] - 1 == pytest.approx(0.0, abs=1e-3)
    assert abs(fit["cx"] - v["cx"]) < 0.1 and abs(fit["cy"] - v["cy"]) < 0.1
    shape = truth.camera_model.shape_names
    free = bundle_adjust(fisheye_scene(truth, depth_noise=0.0), start, ("fx", "fy", "cx", "cy") + shape,
                         iterations=30).camera.as_dict()
    assert free["fx"] / v["fx"] - 1 == pytest.approx(0.0, abs=5e-3)
    assert all(abs(free[n] - v[n]) < 0.01 for n in shape), {n: free[n] - v[n] for n in shape}

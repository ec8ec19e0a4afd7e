"""Fisheye camera models (UCM, EUCM, Double Sphere, Kannala-Brandt) and the fits between them.

Reference values are computed here independently: scalar `math` code written from the published formulas in a
different (but equivalent) formulation where one exists (Mei's sphere form for UCM, the two explicit spheres for DS),
and OpenCV's own cv2.fisheye.projectPoints for the equidistant model."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from selfcal_ros.core.cameras.models import get_camera_model
from selfcal_ros.core.cameras.fisheye_models import DoubleSphereModel, EUCMModel, KannalaBrandtModel, UCMModel
from selfcal_ros.core.cameras.fisheye import FisheyeCamera
from selfcal_ros.core.cameras.fisheye_fit import fit_equidistant, valid_rays
from selfcal_ros.errors import UserError

torch.set_num_threads(2)

# (model, params at 160x120): both alpha regimes of UCM (alpha > 0.5 has a bounded image domain).
CASES = [
    (UCMModel(), [60.0, 61.0, 80.2, 59.1, 0.45]),
    (UCMModel(), [52.0, 52.5, 79.5, 60.3, 0.7]),
    (EUCMModel(), [50.0, 50.4, 80.0, 59.5, 0.62, 1.1]),
    (EUCMModel(), [70.0, 70.0, 79.0, 60.0, 0.4, 0.8]),
    (DoubleSphereModel(), [40.0, 40.2, 79.6, 59.8, -0.2, 0.6]),
    (DoubleSphereModel(), [90.0, 90.0, 80.0, 60.0, 0.3, 0.45]),
    (KannalaBrandtModel(), [50.0, 50.5, 80.0, 60.0, 0.02, -0.01, 0.002, -0.0003]),
]
W, H = 160, 120


def _all_pixels() -> torch.Tensor:
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1)])[None]


@pytest.mark.parametrize("model,params", CASES, ids=[f"{m.name}{i}" for i, (m, _) in enumerate(CASES)])
def test_project_unproject_roundtrip_over_valid_image(model, params):
    p = torch.tensor([params], dtype=torch.float64)
    pix = _all_pixels()
    ok = model.unproject_valid(pix, p)
    assert ok.float().mean() > 0.5                        # a real image, not an empty domain
    rays = model.unproject(pix, p)
    np.testing.assert_allclose(rays.norm(dim=1)[ok[:, 0]].numpy(), 1.0, atol=1e-12)  # unit rays (range depth)
    back, valid = model.project(rays * 7.5, p)               # any range: projection is scale invariant
    assert valid[ok].all()
    err = (back - pix).norm(dim=1, keepdim=True)[ok]
    assert err.max() < 1e-8, float(err.max())


# -- independent scalar references --------------------------------------------------------------------------------
def ucm_mei(X, fx, fy, cx, cy, alpha):
    """Mei / Geyer-Daniilidis: point on the unit sphere, shifted by xi, pinhole with gamma = f / (1 - alpha)."""
    n = math.sqrt(sum(c * c for c in X))
    xs, ys, zs = (c / n for c in X)
    xi = alpha / (1 - alpha)
    gx, gy = fx / (1 - alpha), fy / (1 - alpha)
    return gx * xs / (zs + xi) + cx, gy * ys / (zs + xi) + cy


def eucm_khomutenko(X, fx, fy, cx, cy, alpha, beta):
    x, y, z = X
    rho = math.sqrt(beta * (x * x + y * y) + z * z)
    den = alpha * rho + (1 - alpha) * z
    return fx * x / den + cx, fy * y / den + cy


def ds_two_spheres(X, fx, fy, cx, cy, xi, alpha):
    """Project on sphere 1, shift its centre by xi, project on sphere 2, then UCM-like with alpha."""
    n1 = math.sqrt(sum(c * c for c in X))
    x1, y1, z1 = (c / n1 for c in X)
    z2 = z1 + xi
    n2 = math.sqrt(x1 * x1 + y1 * y1 + z2 * z2)
    x2, y2, z2 = x1 / n2, y1 / n2, z2 / n2
    # UCM of the second sphere's point (written as the Mei shift, alpha / (1 - alpha)).
    e = alpha / (1 - alpha)
    return fx / (1 - alpha) * x2 / (z2 + e) + cx, fy / (1 - alpha) * y2 / (z2 + e) + cy


HAND_POINTS = [(0.0, 0.0, 1.0), (0.3, -0.2, 1.0), (1.0, 0.5, 0.2), (-2.0, 1.0, 0.5), (1.0, 0.0, -0.15),
               (0.2, 3.0, -0.3)]


@pytest.mark.parametrize("model,ref,params", [
    (UCMModel(), ucm_mei, (60.0, 61.0, 80.2, 59.1, 0.45)),
    (UCMModel(), ucm_mei, (52.0, 52.5, 79.5, 60.3, 0.7)),
    (EUCMModel(), eucm_khomutenko, (50.0, 50.4, 80.0, 59.5, 0.62, 1.1)),
    (DoubleSphereModel(), ds_two_spheres, (40.0, 40.2, 79.6, 59.8, -0.2, 0.6)),
    (DoubleSphereModel(), ds_two_spheres, (90.0, 90.0, 80.0, 60.0, 0.3, 0.45)),
], ids=["ucm-lo", "ucm-hi", "eucm", "ds-neg-xi", "ds-pos-xi"])
def test_models_match_published_formulas_on_hand_points(model, ref, params):
    p = torch.tensor([params], dtype=torch.float64)
    X = torch.tensor(HAND_POINTS, dtype=torch.float64).T[None]
    pix, valid = model.project(X, p)
    for i, pt in enumerate(HAND_POINTS):
        if not valid[0, 0, i]:
            continue
        np.testing.assert_allclose(pix[0, :, i].numpy(), ref(pt, *params), rtol=1e-12, atol=1e-9)
        # and back: the pixel unprojects to the point's direction
        ray = model.unproject(pix[:, :, i:i + 1], p)[0, :, 0].numpy()
        np.testing.assert_allclose(ray, np.array(pt) / np.linalg.norm(pt), atol=1e-9)
    assert valid[0, 0, :4].all()                             # the forward points are projectable for every case


def test_validity_limits_match_the_published_bounds():
    # UCM alpha = 0.7 (xi > 1): points with z < -(1 - alpha) / alpha * d are not projectable.
    ucm, p = UCMModel(), torch.tensor([[50.0, 50.0, 80.0, 60.0, 0.7]], dtype=torch.float64)
    lim = math.acos(-(0.3 / 0.7))
    X = torch.tensor([[math.sin(lim - 1e-3), math.sin(lim + 1e-3)], [0, 0],
                      [math.cos(lim - 1e-3), math.cos(lim + 1e-3)]], dtype=torch.float64)[None]
    assert model_valid(ucm, X, p) == [True, False]
    # DS: w2 = (w1 + xi) / sqrt(2 w1 xi + xi^2 + 1), w1 = alpha / (1 - alpha) for alpha <= 0.5.
    ds, p = DoubleSphereModel(), torch.tensor([[50.0, 50.0, 80.0, 60.0, 0.3, 0.45]], dtype=torch.float64)
    w1 = 0.45 / 0.55
    w2 = (w1 + 0.3) / math.sqrt(2 * w1 * 0.3 + 0.09 + 1)
    lim = math.acos(-w2)
    X = torch.tensor([[math.sin(lim - 1e-3), math.sin(lim + 1e-3)], [0, 0],
                      [math.cos(lim - 1e-3), math.cos(lim + 1e-3)]], dtype=torch.float64)[None]
    assert model_valid(ds, X, p) == [True, False]
    # UCM alpha > 0.5: unprojection is defined only for r^2 <= (1 - alpha)^2 / (2 alpha - 1), r in (1 - alpha) m.
    r_max = math.sqrt(0.3 ** 2 / 0.4) / 0.3 * 50.0           # in pixels from the principal point
    pix = torch.tensor([[[80.0 + r_max - 0.01, 80.0 + r_max + 0.01], [60.0, 60.0]]], dtype=torch.float64)
    assert ucm.unproject_valid(pix, torch.tensor([[50.0, 50.0, 80.0, 60.0, 0.7]], dtype=torch.float64))[0, 0].tolist() \
        == [True, False]


def model_valid(model, X, p) -> list[bool]:
    return model.project(X, p)[1][0, 0].tolist()


def test_equidistant_model_matches_opencv_fisheye():
    kb = KannalaBrandtModel()
    K = np.array([[50.0, 0, 80.0], [0, 50.5, 60.0], [0, 0, 1]])
    D = np.array([0.02, -0.01, 0.002, -0.0003])
    p = torch.tensor([[50.0, 50.5, 80.0, 60.0, *D]], dtype=torch.float64)
    pts = np.array([[0.3, -0.2, 1.0], [1.0, 0.5, 0.2], [-2.0, 1.0, 0.5], [0.01, 0.0, 1.0]])  # OpenCV: z > 0 only
    ref, _ = cv2.fisheye.projectPoints(pts[:, None], np.zeros(3), np.zeros(3), K, D)
    pix, valid = kb.project(torch.from_numpy(pts.T)[None], p)
    assert valid.all()
    np.testing.assert_allclose(pix[0].numpy().T, ref[:, 0], atol=1e-9)


def test_scaling_maps_pixels_like_a_resize_and_keeps_shape():
    cam = FisheyeCamera.default("ds", 160, 120)
    half = cam.scaled(80, 60)
    assert half.params[4:] == cam.params[4:]
    X = torch.tensor([[0.3, 1.0, -2.0], [-0.2, 0.5, 1.0], [1.0, 0.2, 0.5]], dtype=torch.float64)[None]
    m = cam.camera_model
    a = m.project(X, cam.tensor())[0]
    b = m.project(X, half.tensor())[0]
    np.testing.assert_allclose(b.numpy(), ((a + 0.5) * 0.5 - 0.5).numpy(), atol=1e-9)


def test_differentiable_wrt_points_and_params():
    for model, params in CASES[:-1]:
        p = torch.tensor([params], dtype=torch.float64, requires_grad=True)
        X = torch.tensor([[0.3, 1.0], [-0.2, 0.5], [1.0, 0.2]], dtype=torch.float64, requires_grad=True)[None]
        assert torch.autograd.gradcheck(lambda q, Y: model.project(Y, q)[0], (p, X))
        pix = torch.tensor([[[70.0, 95.0], [50.0, 66.0]]], dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda q, u: model.unproject(u, q), (p, pix))


def test_registry_has_the_learnable_fisheye_models():
    assert isinstance(get_camera_model("ds"), DoubleSphereModel)
    assert isinstance(get_camera_model("eucm"), EUCMModel) and isinstance(get_camera_model("ucm"), UCMModel)
    with pytest.raises(UserError):
        get_camera_model("equidistant")


# -- fits ---------------------------------------------------------------------------------------------------------
def test_equidistant_fit_of_a_190_degree_double_sphere_camera_is_sub_half_pixel():
    cam = FisheyeCamera.default("ds", 320, 240, fov_deg=190.0)       # image circle spans the width
    pix, rays = valid_rays(cam.camera_model, cam.tensor()[0], 320, 240, 5.0, 190.0)
    angle = np.degrees(np.arctan2(np.linalg.norm(rays[:2].numpy(), axis=0), rays[2].numpy()))
    assert angle.max() > 94.0                                # the fit really covers the whole 190 degrees
    K, D, rms = fit_equidistant(cam.camera_model, cam.tensor()[0], 320, 240, 5.0, 190.0)
    assert rms < 0.5, rms
    # Check the fitted K, D independently: OpenCV's projection of the forward (z > 0) rays.
    fwd = rays[2].numpy() > 0.05
    ref, _ = cv2.fisheye.projectPoints(rays.numpy().T[fwd][:, None], np.zeros(3), np.zeros(3), K, D)
    err = np.linalg.norm(ref[:, 0] - pix.numpy().T[fwd], axis=1)
    assert np.sqrt((err ** 2).mean()) < 0.5 and err.max() < 1.5, (err.mean(), err.max())


@pytest.mark.parametrize("model", ["ucm", "eucm", "ds"])
def test_equidistant_camera_info_converts_back_to_each_model(model):
    cam = FisheyeCamera.default(model, 160, 120)
    info, rms = cam.camera_info_and_residual(frame_id="cam")
    assert info["distortion_model"] == "equidistant" and len(info["d"]) == 4 and rms < 0.05
    back = FisheyeCamera.from_camera_info(info, model)
    np.testing.assert_allclose(back.params[:4], cam.params[:4], rtol=1e-3, atol=0.05)
    np.testing.assert_allclose(back.params[4:], cam.params[4:], rtol=2e-3, atol=2e-3)
    assert back.fit_rms_px is not None and back.fit_rms_px < 0.05


def test_conversion_refuses_a_pinhole_camera_info():
    info = FisheyeCamera.default("ucm", 64, 48).to_camera_info()
    info["distortion_model"] = "plumb_bob"
    with pytest.raises(UserError, match="equidistant"):
        FisheyeCamera.from_camera_info(info, "ucm")
    with pytest.raises(UserError):
        FisheyeCamera("ds", 64, 48, (1.0, 1.0, 2.0))


def test_a_fisheye_camera_info_is_refused_for_pinhole_by_the_node_and_the_replay():
    """One refusal (cameras.registry.camera_from_info) behind both readers: the session's and the replay's."""
    from selfcal_ros.core.cameras.registry import camera_from_info
    from selfcal_ros.params import defaults
    from selfcal_ros.replay import _camera
    from selfcal_ros.session.runtime import CalibrationSession

    info = FisheyeCamera.default("ucm", 64, 48).to_camera_info()
    with pytest.raises(UserError, match="equidistant .*camera_model is pinhole"):
        camera_from_info(info, "pinhole")
    with pytest.raises(UserError, match="^b.mcap: camera_info is equidistant"):
        _camera(info, "pinhole", "b.mcap")
    session = CalibrationSession({**defaults(), "camera_model": "pinhole"}, lambda *a: None, lambda *a: None)
    with pytest.raises(UserError, match="camera_model is pinhole"):
        session.camera_from_info(info)
    assert camera_from_info(info, "ucm").model == "ucm"


def test_calibration_yaml_keeps_native_parameters_and_reads_as_equidistant(tmp_path):
    from selfcal_ros.core.cameras.calib_file import read_camera_info_yaml

    cam = FisheyeCamera.default("ds", 96, 72, fov_deg=185.0)
    rms = cam.save_yaml(tmp_path / "cam.yaml", "front")
    info = read_camera_info_yaml(tmp_path / "cam.yaml")               # what ROS tools see
    assert info["distortion_model"] == "equidistant" and len(info["d"]) == 4 and rms < 0.05
    assert FisheyeCamera.load_yaml(tmp_path / "cam.yaml", "ds") == cam    # native block, exact
    ucm = FisheyeCamera.load_yaml(tmp_path / "cam.yaml", "ucm")           # other model: fitted
    assert ucm.model == "ucm" and ucm.fit_rms_px is not None
    (tmp_path / "bad.yaml").write_text("image_width: 96\n")
    with pytest.raises(UserError):
        FisheyeCamera.load_yaml(tmp_path / "bad.yaml", "ds")

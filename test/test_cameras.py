"""One Camera interface (core/cameras/): every model projects, unprojects, lifts, rescales, differentiates and
converts to CameraInfo the same way, in numpy and torch, and the registry builds any of them by name."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.cameras import Camera
from selfcal_ros.core.cameras.base import Camera as Base
from selfcal_ros.core.cameras.registry import CAMERA_TYPES, camera_from_info, camera_from_values, camera_type
from selfcal_ros.core.cameras.distorted import DistortedPinhole, LensDistortion
from selfcal_ros.core.cameras.fisheye import FisheyeCamera
from selfcal_ros.errors import UserError


def cameras() -> list[Camera]:
    lens = LensDistortion("plumb_bob", (-0.28, 0.07, 1e-3, -5e-4, 0.0))
    pin = PinholeCamera(640, 192, 371.8, 369.4, 314.1, 88.5)
    return [pin, DistortedPinhole.of(pin, lens)] + [FisheyeCamera.default(m, 320, 240) for m in ("ucm", "eucm", "ds")]


def _points(cam: Camera, n: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """n pixels well inside the image (and a fisheye's circle) and their depths as the camera pairs them."""
    rng = np.random.default_rng(0)
    w, h = cam.width, cam.height
    pix = np.stack([rng.uniform(0.2 * w, 0.8 * w, n), rng.uniform(0.2 * h, 0.8 * h, n)], 1)
    return pix, rng.uniform(2.0, 30.0, n)


@pytest.mark.parametrize("cam", cameras(), ids=lambda c: c.model_name + ("+lens" if c.lens is not None else ""))
def test_lift_then_project_returns_the_pixels(cam):
    assert isinstance(cam, Base)
    pix, depth = _points(cam)
    X, ok = cam.lift(pix, depth)
    back, ok2 = cam.project(X)
    assert ok.all() and ok2.all()
    np.testing.assert_allclose(back, pix, atol=1e-6)
    rays, _ = cam.unproject(pix)         # what the depth pairs with: z = 1 (pinhole) or unit rays (fisheye)
    np.testing.assert_allclose(rays[:, 2] if cam.depth_kind == "z" else np.linalg.norm(rays, axis=1), 1.0)
    q, okq = cam.normalised(pix)         # the z = 1 plane, within 60 deg of the axis: the same ray direction
    u = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    assert np.array_equal(okq, u[:, 2] > np.cos(np.radians(60.0))) and okq.sum() >= 10
    d = np.c_[q, np.ones(len(q))]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    np.testing.assert_allclose(d[okq], u[okq], atol=1e-9)


@pytest.mark.parametrize("cam", [c for c in cameras() if c.lens is None], ids=lambda c: c.model_name)
def test_torch_and_numpy_agree_and_the_jacobian_is_the_derivative(cam):
    pix, depth = _points(cam, 20)
    X, _ = cam.lift(pix, depth)
    pt, okt = cam.project(torch.from_numpy(X))
    assert isinstance(pt, torch.Tensor) and bool(okt.all())
    np.testing.assert_allclose(pt.numpy(), cam.project(X)[0], atol=1e-9)
    rt, _ = cam.unproject(torch.from_numpy(pix))
    np.testing.assert_allclose(rt.numpy(), cam.unproject(pix)[0], atol=1e-12)
    # d pixel / d params from autograd through the torch model: the Jacobian's reference
    p = cam.tensor().requires_grad_(True)
    out, _ = cam.camera_model.project(torch.from_numpy(X).T[None], p)
    J = np.stack([np.stack([torch.autograd.grad(out[0, k, i], p, retain_graph=True)[0][0].numpy() for k in (0, 1)])
                  for i in range(len(X))])
    np.testing.assert_allclose(cam.jacobian(X), J, rtol=1e-5, atol=1e-5)


def test_a_lens_projects_like_opencv():
    cam = cameras()[1]
    pix, depth = _points(cam)
    X, _ = cam.lift(pix, depth)
    cv, _ = cv2.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.lens.cv)
    np.testing.assert_allclose(cam.project(X)[0], cv.reshape(-1, 2), atol=1e-9)
    assert cam.jacobian(X).shape == (len(X), 2, 6)      # fx fy cx cy k1 k2, numeric through the lens
    assert np.abs(cam.jacobian(X)[:, :, 4]).max() > 1.0  # k1 moves the pixels


@pytest.mark.parametrize("cam", cameras(), ids=lambda c: c.model_name + ("+lens" if c.lens is not None else ""))
def test_scaling_follows_the_pixel_centre_rule(cam):
    pix, depth = _points(cam, 10)
    X, _ = cam.lift(pix, depth)
    half = cam.scaled(cam.width // 2, cam.height // 2)
    assert type(half) is type(cam) and half.model_name == cam.model_name
    np.testing.assert_allclose(half.project(X)[0], (pix + 0.5) * 0.5 - 0.5, atol=1e-6)


def test_the_registry_builds_every_model_by_name_and_from_camera_info():
    assert set(CAMERA_TYPES) == {"pinhole", "ucm", "eucm", "ds"}
    with pytest.raises(UserError, match="unknown camera model"):
        camera_type("kb9")
    for cam in cameras():
        # What callers read instead of asking for a class: the lens, the field of view, the wire format's fit.
        info, rms = cam.camera_info_and_residual("cam0", [0.0] * 5, "plumb_bob")
        assert info["frame_id"] == "cam0"
        # one signature for every camera: what it publishes is what its CameraInfo says
        assert cam.to_camera_info("cam0", [0.0] * 5, "plumb_bob") == info
        if cam.model_name == "pinhole":
            assert cam.fov_deg is None and rms is None and info["distortion_model"] == "plumb_bob"
        else:
            assert cam.lens is None and cam.fov_deg > 0 and rms >= 0 and info["distortion_model"] == "equidistant"
        if cam.lens is not None:       # a DistortedPinhole publishes its own D, whatever D it is given
            assert info["d"] == list(cam.lens.coeffs) and info["distortion_model"] == cam.lens.model
            continue
        again = camera_from_values(cam.model_name, cam.width, cam.height, cam.as_dict())
        assert again == cam and again.param_names == cam.param_names
        back = camera_from_info(cam.to_camera_info(), cam.model_name)   # fisheye: through an equidistant fit
        np.testing.assert_allclose(list(back.as_dict().values())[:4], list(cam.as_dict().values())[:4],
                                   rtol=2e-3, atol=0.05)

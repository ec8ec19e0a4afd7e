"""Fisheye models inside the learner: IntrinsicNet bounds and initialisation, SelfCalModel's masked warp and loss,
and K-only recovery on a synthetic fisheye `turns` sequence with true depth (range) and pose."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from selfcal_ros.core.cameras.fisheye import FisheyeCamera, lens_mask_from_images
from selfcal_ros.core.model import ModelConfig, SelfCalModel
from selfcal_ros.core.networks import IntrinsicNet
from selfcal_ros.data.synthetic import generate
from selfcal_ros.errors import UserError

torch.set_num_threads(2)


@pytest.mark.parametrize("model", ["ucm", "eucm", "ds"])
def test_intrinsic_net_starts_at_the_nominal_and_stays_in_the_valid_domain(model):
    nominal = FisheyeCamera.default(model, 320, 240)
    net = IntrinsicNet(160, 120, model, nominal)
    cam = net.camera()
    assert isinstance(cam, FisheyeCamera) and cam.model == model
    np.testing.assert_allclose(cam.params, nominal.scaled(160, 120).params, rtol=1e-5, atol=1e-4)
    # Whatever the raw parameters become, the values stay where the model is defined (and UCM alpha < 0.8).
    domain = cam.camera_model.shape_domain
    for fill in (-40.0, 40.0):
        with torch.no_grad():
            for n in net.names:
                net.raw[n].fill_(fill)
        v = dict(zip(net.names, net.values().tolist()))
        for name, (lo, hi) in domain.items():
            assert lo <= v[name] <= hi, (name, v[name])
        if model == "ucm":
            assert v["alpha"] <= 0.8 + 1e-6
        assert 0 <= v["fx"] <= 280 + 2 * nominal.scaled(160, 120).fx and 0 <= v["cx"] <= 160
        if fill > 0:
            assert net.camera().model == model          # still a valid camera at the bounds


def test_intrinsic_net_refuses_a_camera_of_another_model_and_config_checks_the_name():
    with pytest.raises(UserError):
        IntrinsicNet(64, 48, "ds", FisheyeCamera.default("ucm", 64, 48))
    with pytest.raises(UserError):
        ModelConfig(camera_model="fisheye-ish")
    assert ModelConfig(camera_model="eucm", width=64, height=64).camera_model == "eucm"


def test_fisheye_forward_masks_the_image_circle_and_has_finite_gradients():
    torch.manual_seed(0)
    cfg = ModelConfig(camera_model="ucm", width=64, height=64, scales=(0,))
    nominal = FisheyeCamera.default("ucm", 64, 64, alpha=0.78)          # near the clamp
    model = SelfCalModel(cfg, nominal)
    frames = torch.rand(1, 3, 3, 64, 64)
    losses, out = model(frames)
    assert torch.isfinite(losses["loss"])
    losses["loss"].backward()
    grads = [p.grad for p in model.intrinsics.trainable_parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    # Pixels outside the lens circle never count as valid.
    lens = model.intrinsics.lens_mask()
    assert lens.shape == (1, 1, 64, 64) and not lens[0, 0, 0, 0] and lens[0, 0, 32, 32]
    for f in (-1, 1):
        assert not out[("valid", f, 0)][:, :, ~lens[0, 0]].any()


@pytest.fixture(scope="module")
def ds_turns():
    return generate("turns", frames=5, seed=1, width=256, height=192, camera_model="ds")


def test_k_only_optimisation_recovers_double_sphere_intrinsics(ds_turns):
    """True range depth and pose, intrinsics only, from a nominal 2 % off in fx, fy and off in xi, alpha."""
    seq = ds_turns
    H, W = seq.height, seq.width
    true = seq.camera
    nominal = FisheyeCamera("ds", W, H, (true.fx * 1.02, true.fy * 1.02, true.cx + 1.0, true.cy - 1.0,
                                         true.params[4] + 0.02, true.params[5] - 0.02))
    cfg = ModelConfig(camera_model="ds", width=W, height=H, scales=(0,), automask=False)
    model = SelfCalModel(cfg, nominal)
    img = torch.from_numpy(seq.images).permute(0, 3, 1, 2).float() / 255
    # The image circle is measured from the images (black outside), not taken from the 2 %-off nominal.
    lens = lens_mask_from_images(seq.images)
    assert (lens & ~torch.from_numpy(seq.valid)).sum() == 0 and lens.float().mean() > 0.97 * seq.valid.mean()
    model.intrinsics.set_lens_mask(lens)
    targets = [1, 2, 3]
    frames = torch.stack([img[[t - 1, t, t + 1]] for t in targets])                 # (B, 3, 3, H, W)
    depth = torch.from_numpy(seq.depth[targets])[:, None]                          # range (B, 1, H, W)
    pose = {f: torch.from_numpy(np.stack([seq.relative_pose(t, t + f) for t in targets])).float() for f in (-1, 1)}
    opt = torch.optim.LBFGS(model.intrinsics.trainable_parameters(), lr=1.0, max_iter=40,
                            line_search_fn="strong_wolfe", tolerance_grad=1e-9, tolerance_change=1e-12)

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = model(frames, depth=depth, pose=pose)[0]["loss"]
        loss.backward()
        return loss

    opt.step(closure)
    cam = model.camera()
    fx_err = abs(cam.fx / true.fx - 1)
    xi_err, alpha_err = (abs(cam.params[i] / true.params[i] - 1) for i in (4, 5))
    assert fx_err < 0.005 and xi_err < 0.02 and alpha_err < 0.02, (cam.params, true.params)
    assert abs(cam.cx - true.cx) < 0.3 and abs(cam.cy - true.cy) < 0.3


def test_fisheye_checkpoint_round_trip_keeps_the_native_camera(tmp_path):
    nominal = FisheyeCamera.default("eucm", 64, 64, fov_deg=185.0)
    model = SelfCalModel(ModelConfig(camera_model="eucm", width=64, height=64, scales=(0,)), nominal)
    model.save_checkpoint(tmp_path / "m.pt")
    back = SelfCalModel.load_checkpoint(tmp_path / "m.pt")
    cam = back.camera()
    assert isinstance(cam, FisheyeCamera) and cam.fov_deg == 185.0
    np.testing.assert_allclose(cam.params, nominal.params, rtol=1e-5)
    with pytest.raises(UserError):
        SelfCalModel.load_checkpoint(tmp_path / "m.pt", expect=ModelConfig(camera_model="ds", width=64, height=64,
                                                                             scales=(0,)))

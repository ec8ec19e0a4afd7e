"""SelfCalModel: forward outputs, overrides, gradients, parameter groups, checkpoints."""
from __future__ import annotations

import pickle

import pytest
import torch

from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.model import CHECKPOINT_FORMAT, ModelConfig, SelfCalModel, read_checkpoint
from selfcal_ros.errors import UserError

torch.set_num_threads(2)
W, H = 128, 64
NOMINAL = PinholeCamera(W, H, 80.0, 81.0, 63.0, 33.0)


@pytest.fixture(scope="module")
def model() -> SelfCalModel:
    torch.manual_seed(0)
    return SelfCalModel(ModelConfig(width=W, height=H), nominal=NOMINAL)


def _frames(b: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(1)
    base = torch.rand(b, 1, 3, H, W, generator=g)
    return (base + 0.05 * torch.rand(b, 3, 3, H, W, generator=g)).clamp(0, 1)


def test_forward_outputs_and_gradients(model):
    model.zero_grad()
    losses, out = model(_frames(2))
    assert set(losses) == {"loss", "photometric", "smoothness"}
    assert torch.isfinite(losses["loss"]) and losses["smoothness"] > 0
    for s in range(4):
        assert out[("disp", s)].shape == (2, 1, H // 2 ** s, W // 2 ** s)
        d = out[("depth", s)]
        assert d.shape == (2, 1, H, W) and d.min() >= 0.1 - 1e-4 and d.max() <= 100.0 + 1e-3
        for f in (-1, 1):
            assert out[("warped", f, s)].shape == (2, 3, H, W) and out[("valid", f, s)].dtype == torch.bool
    for f in (-1, 1):
        assert out[("pose", f)].shape == (2, 4, 4)
    assert out["K"].shape == (2, 3, 3) and out["automask"].shape == (2, 1, H, W)
    losses["loss"].backward()
    # gradients reach all three nets, K included
    assert model.depth_net.encoder.conv1.weight.grad.abs().sum() > 0
    assert model.pose_net.decoder.pose2.weight.grad.abs().sum() > 0
    assert all(p.grad is not None and p.grad != 0 for p in model.intrinsics.trainable_parameters())


def test_depth_and_pose_overrides(model):
    frames = _frames()
    depth = torch.full((1, 1, H, W), 7.0)
    T = torch.eye(4)
    losses, out = model(frames, depth=depth, pose={-1: T, 1: T})
    assert torch.equal(out[("depth", 0)], depth) and ("disp", 0) not in out and ("depth", 1) not in out
    assert torch.equal(out[("pose", -1)], T.expand(1, 4, 4))
    # identity pose warps nothing: the warped source is the source itself
    assert torch.allclose(out[("warped", 1, 0)], frames[:, 2], atol=1e-5)
    assert losses["smoothness"] == 0


def test_predict_helpers(model):
    img = _frames()[:, 1]
    with torch.no_grad():
        depth = model.predict_depth(img)
        T = model.predict_pose(img, img)
        T2 = model.predict_pose(img, img, src_is_later=True)
    assert depth.shape == (1, 1, H, W) and T.shape == (1, 4, 4) and T2.shape == (1, 4, 4)
    assert torch.allclose(T[0, 3], torch.tensor([0.0, 0, 0, 1]))
    with pytest.raises(UserError, match="multiple of 32"):
        model(torch.rand(1, 3, 3, 60, 100))


def test_parameter_groups():
    m = SelfCalModel(ModelConfig(width=W, height=H, aspect_tie=True), nominal=NOMINAL)
    groups = m.parameter_groups(1e-4, 1e-2)
    assert [g["name"] for g in groups] == ["networks", "intrinsics"] and groups[1]["lr"] == 1e-2
    assert len(groups[1]["params"]) == 3  # fy is tied to fx
    n_nets = sum(p.numel() for p in groups[0]["params"])
    assert n_nets == sum(p.numel() for p in m.depth_net.parameters()) + sum(p.numel() for p in m.pose_net.parameters())
    torch.optim.Adam(groups)
    fixed = SelfCalModel(ModelConfig(width=W, height=H, learn_intrinsics=False), nominal=NOMINAL)
    assert [g["name"] for g in fixed.parameter_groups(1e-4, 1e-2)] == ["networks"]
    assert fixed.camera().as_dict() == pytest.approx({"fx": 80.0, "fy": 81.0, "cx": 63.0, "cy": 33.0}, rel=1e-5)


def test_checkpoint_round_trip(tmp_path, model):
    with torch.no_grad():
        model.intrinsics.raw["cx"].add_(0.1)
    path = tmp_path / "m.ckpt"
    model.save_checkpoint(path, extra={"epoch": 3, "metrics": {"abs_rel": 0.12}, "tags": ["a", "b"]})
    raw = read_checkpoint(path)
    assert raw["format"] == CHECKPOINT_FORMAT and raw["config"]["encoder_layers"] == 18
    assert raw["camera"]["width"] == W and raw["camera"]["cx"] == pytest.approx(model.camera().cx)
    loaded = SelfCalModel.load_checkpoint(path, expect=ModelConfig(width=W, height=H))
    assert loaded.camera() == model.camera() and loaded.extra["epoch"] == 3
    for (k, a), b in zip(model.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(a, b), k
    model.eval(), loaded.eval()
    img = _frames()[:, 1]
    with torch.no_grad():
        assert torch.equal(model.predict_depth(img), loaded.predict_depth(img))
    model.train()
    assert list(tmp_path.iterdir()) == [path]  # atomic save leaves no temporary file


def test_checkpoint_half(tmp_path, model):
    full, small = tmp_path / "f.ckpt", tmp_path / "h.ckpt"
    model.save_checkpoint(full)
    model.save_checkpoint(small, half=True)
    assert small.stat().st_size < 0.6 * full.stat().st_size
    sd = read_checkpoint(small)["state_dict"]
    assert sd["depth_net.encoder.conv1.weight"].dtype == torch.float16
    assert sd["intrinsics.raw.fx"].dtype == torch.float32  # K keeps full precision
    loaded = SelfCalModel.load_checkpoint(small)
    assert loaded.depth_net.encoder.conv1.weight.dtype == torch.float32
    assert loaded.camera() == model.camera()
    assert torch.allclose(loaded.depth_net.encoder.conv1.weight, model.depth_net.encoder.conv1.weight, atol=1e-3)


def test_checkpoint_refuses_other_files(tmp_path, model):
    cases = {"garbage.ckpt": b"\x89PNG\r\n\x1a\n" + bytes(200), "empty.ckpt": b""}
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
    with open(tmp_path / "pickle.ckpt", "wb") as f:
        pickle.dump({"format": CHECKPOINT_FORMAT, "x": NOMINAL}, f)  # arbitrary objects: refused
    torch.save(model.state_dict(), tmp_path / "state_dict.ckpt")  # a plain state_dict is not a checkpoint
    torch.save({"format": "other/1", "config": {}, "state_dict": {}}, tmp_path / "other.ckpt")
    for name in ["garbage.ckpt", "empty.ckpt", "pickle.ckpt", "state_dict.ckpt", "other.ckpt"]:
        with pytest.raises(UserError, match="is not a selfcal_ros checkpoint"):
            SelfCalModel.load_checkpoint(tmp_path / name)
    with pytest.raises(UserError, match="not found"):
        SelfCalModel.load_checkpoint(tmp_path / "missing.ckpt")


def test_checkpoint_config_mismatch(tmp_path, model):
    path = tmp_path / "m.ckpt"
    model.save_checkpoint(path)
    with pytest.raises(UserError) as e:
        SelfCalModel.load_checkpoint(path, expect=ModelConfig(encoder_layers=50, width=640, height=192))
    msg = str(e.value)
    assert "encoder_layers 18 != 50" in msg and "width 128 != 640" in msg and "height" in msg
    assert "camera_model" not in msg
    # training-only fields are not architecture: they are taken from `expect`
    loaded = SelfCalModel.load_checkpoint(path, expect=ModelConfig(width=W, height=H, aspect_tie=False,
                                                                    learn_intrinsics=False))
    assert not loaded.intrinsics.aspect_tie and loaded.intrinsics.trainable_parameters() == []
    assert loaded.camera().fy == pytest.approx(model.camera().fy)
    with pytest.raises(TypeError):
        model.save_checkpoint(path, extra={"bad": object()})

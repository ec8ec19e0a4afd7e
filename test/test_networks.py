"""ResNet encoders (torchvision naming), depth and pose decoders, IntrinsicNet."""
from __future__ import annotations

import pytest
import torch

from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.networks import DepthDecoder, IntrinsicNet, PoseDecoder, ResnetEncoder
from selfcal_ros.errors import UserError

torch.set_num_threads(2)


def _bn(prefix: str, ch: int) -> list[tuple[str, tuple]]:
    return [(f"{prefix}.weight", (ch,)), (f"{prefix}.bias", (ch,)), (f"{prefix}.running_mean", (ch,)),
            (f"{prefix}.running_var", (ch,)), (f"{prefix}.num_batches_tracked", ())]


def torchvision_resnet_keys(depth: int, in_ch: int = 3) -> list[tuple[str, tuple]]:
    """torchvision's ResNet state_dict (without fc) written out from He et al. 2016, table 1: stage widths
    64/128/256/512, blocks per stage, basic blocks (two 3x3) for 18/34, bottlenecks (1x1, 3x3, 1x1 x4) for 50;
    a projection shortcut `downsample.0` (1x1 conv) + `downsample.1` (BN) on the first block of a stage whose
    input and output differ."""
    blocks = {18: [2, 2, 2, 2], 34: [3, 4, 6, 3], 50: [3, 4, 6, 3]}[depth]
    bottleneck = depth >= 50
    keys = [("conv1.weight", (64, in_ch, 7, 7))] + _bn("bn1", 64)
    c_in = 64
    for stage, (width, n) in enumerate(zip([64, 128, 256, 512], blocks), start=1):
        c_out = width * 4 if bottleneck else width
        for b in range(n):
            p = f"layer{stage}.{b}"
            if bottleneck:
                keys += [(f"{p}.conv1.weight", (width, c_in, 1, 1))] + _bn(f"{p}.bn1", width)
                keys += [(f"{p}.conv2.weight", (width, width, 3, 3))] + _bn(f"{p}.bn2", width)
                keys += [(f"{p}.conv3.weight", (c_out, width, 1, 1))] + _bn(f"{p}.bn3", c_out)
            else:
                keys += [(f"{p}.conv1.weight", (width, c_in, 3, 3))] + _bn(f"{p}.bn1", width)
                keys += [(f"{p}.conv2.weight", (width, width, 3, 3))] + _bn(f"{p}.bn2", width)
            if b == 0 and (stage > 1 or c_in != c_out):
                keys += [(f"{p}.downsample.0.weight", (c_out, c_in, 1, 1))] + _bn(f"{p}.downsample.1", c_out)
            c_in = c_out
    return keys


@pytest.mark.parametrize("depth", [18, 34, 50])
def test_resnet_state_dict_matches_torchvision_naming(depth):
    enc = ResnetEncoder(depth)
    got = [(k, tuple(v.shape)) for k, v in enc.state_dict().items()]
    assert got == torchvision_resnet_keys(depth)


@pytest.mark.parametrize("depth,channels", [(18, [64, 64, 128, 256, 512]), (50, [64, 256, 512, 1024, 2048])])
def test_encoder_features(depth, channels):
    enc = ResnetEncoder(depth).eval()
    assert enc.num_ch_enc == channels
    with torch.no_grad():
        feats = enc(torch.rand(1, 3, 64, 96))
    assert [tuple(f.shape) for f in feats] == [(1, c, 64 // 2 ** (i + 1), 96 // 2 ** (i + 1))
                                             for i, c in enumerate(channels)]


def _fake_torchvision_file(path, depth: int) -> dict:
    g = torch.Generator().manual_seed(depth)
    sd = {}
    for k, shape in torchvision_resnet_keys(depth):
        sd[k] = torch.tensor(7) if k.endswith("num_batches_tracked") else torch.randn(shape, generator=g)
    sd["fc.weight"] = torch.randn(1000, 512 * (4 if depth >= 50 else 1), generator=g)
    sd["fc.bias"] = torch.randn(1000, generator=g)
    torch.save(sd, path)
    return sd


def test_loads_local_torchvision_weights(tmp_path):
    path = tmp_path / "resnet18-f37072fd.pth"
    sd = _fake_torchvision_file(path, 18)
    enc = ResnetEncoder(18, weights_path=path)
    assert torch.equal(enc.state_dict()["layer3.0.downsample.0.weight"], sd["layer3.0.downsample.0.weight"])
    assert torch.equal(enc.conv1.weight, sd["conv1.weight"])
    # pose encoder: 6 input channels, conv1 repeated per image and halved
    pose = ResnetEncoder(18, num_input_images=2, weights_path=path)
    assert pose.conv1.weight.shape == (64, 6, 7, 7)
    assert torch.allclose(pose.conv1.weight, torch.cat([sd["conv1.weight"]] * 2, 1) / 2)
    assert torch.equal(pose.layer4[1].conv2.weight, sd["layer4.1.conv2.weight"])


def test_bad_weights_files(tmp_path):
    with pytest.raises(UserError, match="not found"):
        ResnetEncoder(18, weights_path=tmp_path / "missing.pth")
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"\x00not a torch file" * 10)
    with pytest.raises(UserError):
        ResnetEncoder(18, weights_path=junk)
    r50 = tmp_path / "r50.pth"
    _fake_torchvision_file(r50, 50)
    with pytest.raises(UserError, match="ResNet-18"):
        ResnetEncoder(18, weights_path=r50)
    with pytest.raises(UserError):
        ResnetEncoder(101)


def test_depth_decoder_scales():
    enc = ResnetEncoder(18)
    dec = DepthDecoder(enc.num_ch_enc)
    out = dec(enc(torch.rand(1, 3, 64, 64)))
    assert sorted(out) == [("disp", s) for s in range(4)]
    for s in range(4):
        d = out[("disp", s)]
        assert d.shape == (1, 1, 64 // 2 ** s, 64 // 2 ** s) and (d > 0).all() and (d < 1).all()
    # ELU + reflection padding as in DESIGN.md
    assert any(isinstance(m, torch.nn.ELU) for m in dec.modules())
    assert any(isinstance(m, torch.nn.ReflectionPad2d) for m in dec.modules())
    sub = DepthDecoder(enc.num_ch_enc, scales=(0,))
    assert list(sub(enc(torch.rand(1, 3, 64, 64)))) == [("disp", 0)]


def test_pose_decoder_outputs_small_motion():
    enc = ResnetEncoder(18, num_input_images=2)
    dec = PoseDecoder(enc.num_ch_enc)
    aa, t = dec(enc(torch.rand(2, 6, 32, 64)))
    assert aa.shape == (2, 1, 3) and t.shape == (2, 1, 3)
    assert aa.abs().max() < 0.1 and t.abs().max() < 0.1  # the 0.01 scale keeps the initial motion near identity
    (aa.sum() + t.sum()).backward()
    assert enc.conv1.weight.grad.abs().sum() > 0


NOMINAL = PinholeCamera(640, 192, 370.0, 372.0, 321.0, 95.0)


def test_intrinsics_default_and_nominal_init():
    net = IntrinsicNet(640, 192)
    assert net.camera().as_dict() == pytest.approx({"fx": 416.0, "fy": 416.0, "cx": 320.0, "cy": 96.0})
    net = IntrinsicNet(640, 192, nominal=NOMINAL)
    assert net.camera().as_dict() == pytest.approx(NOMINAL.as_dict(), rel=1e-5)
    K = net()
    assert K.shape == (3, 3) and K[2].tolist() == [0, 0, 1] and K[0, 1] == 0
    # a nominal at another resolution is scaled
    half = IntrinsicNet(320, 96, nominal=NOMINAL).camera()
    assert half.as_dict() == pytest.approx(NOMINAL.scaled(320, 96).as_dict(), rel=1e-5)
    # a long lens beyond H + W still initialises exactly
    tele = PinholeCamera(640, 192, 2000.0, 2000.0, 320.0, 96.0)
    assert IntrinsicNet(640, 192, nominal=tele).camera().fx == pytest.approx(2000.0, rel=1e-5)


def test_intrinsics_sigmoid_bounds():
    net = IntrinsicNet(640, 192)
    with torch.no_grad():
        for p in net.raw.values():
            p.fill_(50.0)
    c = net.camera()
    assert c.fx <= 832 and c.cx <= 640 and c.cy <= 192


def test_intrinsics_aspect_tie_and_freezing():
    net = IntrinsicNet(640, 192, nominal=NOMINAL, aspect_tie=True)
    assert [n for n in net.names if net.raw[n].requires_grad] == ["fx", "cx", "cy"]
    with torch.no_grad():
        net.raw["fx"].add_(0.3)
    c = net.camera()
    assert c.fy / c.fx == pytest.approx(372.0 / 370.0, rel=1e-6)
    net().sum().backward()
    assert net.raw["fx"].grad != 0 and net.raw["fy"].grad is None
    # untying keeps the current fy value and makes it trainable
    net.set_aspect_tie(False)
    assert net.camera().fy == pytest.approx(c.fy, rel=1e-5) and net.raw["fy"].requires_grad
    net = IntrinsicNet(640, 192, nominal=NOMINAL, frozen=("cx", "cy"))
    assert [net.raw[n].requires_grad for n in net.names] == [True, True, False, False]
    assert len(net.trainable_parameters()) == 2
    net.set_frozen(())
    assert len(net.trainable_parameters()) == 4
    with pytest.raises(UserError):
        net.set_frozen(("k1",))


def test_intrinsics_set_camera():
    net = IntrinsicNet(320, 96)
    net.set_camera(NOMINAL)
    assert net.camera().as_dict() == pytest.approx(NOMINAL.scaled(320, 96).as_dict(), rel=1e-5)

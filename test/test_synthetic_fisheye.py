"""Synthetic fisheye sequences: geometric consistency through the camera model, masks, bags, CLI."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from conftest import run_cli
from selfcal_ros.core.cameras.fisheye import FisheyeCamera
from selfcal_ros.data.bags import INFO_TOPIC, TRUTH_TOPIC, read_camera_info, read_frames
from selfcal_ros.data.scene import SKY_RANGE_M
from selfcal_ros.data.synthetic import generate

torch.set_num_threads(2)


def fisheye_warp_error(seq, t: int, params: tuple[float, ...]) -> float:
    """Mean |frame t warped into t+1 - frame t+1| over pixels valid and visible in both, with camera `params`.

    Each valid pixel of t+1 is unprojected (unit ray) x its rendered RANGE, moved by T_t_(t+1), projected with the
    model and sampled from frame t; occluded samples (range mismatch) and samples off the image circle drop out."""
    H, W = seq.height, seq.width
    model = seq.camera.camera_model
    p = torch.tensor([params], dtype=torch.float64)
    v, u = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64), indexing="ij")
    pix = torch.from_numpy(np.stack([u.ravel(), v.ravel()]))[None]
    X = model.unproject(pix, p)[0].numpy() * seq.depth[t + 1].reshape(1, -1)
    T = seq.relative_pose(t + 1, t)
    Xs = T[:3, :3] @ X + T[:3, 3:4]
    q, ok = model.project(torch.from_numpy(Xs)[None], p)
    us = q[0, 0].numpy().reshape(H, W).astype(np.float32)
    vs = q[0, 1].numpy().reshape(H, W).astype(np.float32)
    warped = cv2.remap(seq.images[t], us, vs, cv2.INTER_LINEAR).astype(np.float32) / 255
    rng_src = cv2.remap(seq.depth[t], us, vs, cv2.INTER_NEAREST)
    valid_src = cv2.remap(seq.valid.astype(np.uint8), us, vs, cv2.INTER_NEAREST) > 0
    r = np.linalg.norm(Xs, axis=0).reshape(H, W)
    valid = (seq.valid & ok[0, 0].numpy().reshape(H, W) & valid_src & (us > 0) & (us < W - 1) & (vs > 0)
             & (vs < H - 1) & (np.abs(rng_src - r) < 0.05 * r))
    assert valid.sum() > 0.6 * seq.valid.sum()
    err = np.abs(warped - seq.images[t + 1].astype(np.float32) / 255).mean(-1)
    return float(err[valid].mean())


@pytest.fixture(scope="module", params=["ucm", "eucm", "ds"])
def fisheye_seq(request):
    return generate("turns", frames=3, seed=3, width=192, height=144, camera_model=request.param)


def test_true_model_warps_consistently_and_wrong_focal_or_shape_is_worse(fisheye_seq):
    cam = fisheye_seq.camera

    def err(i: int, scale: float = 1.0, delta: float = 0.0) -> float:
        q = list(cam.params)
        q[i] = q[i] * scale + delta
        if i == 0:
            q[1] *= scale                                  # focal length: fx and fy together
        return float(np.mean([fisheye_warp_error(fisheye_seq, t, tuple(q)) for t in range(2)]))

    true = err(0)
    assert true < 0.025, true
    # Truth is the minimum: 5 % focal error either way, and a shape error, are clearly worse.
    shape = cam.camera_model.param_names.index("alpha")
    focal = [err(0, 0.95), err(0, 1.05)]
    alpha = [err(shape, delta=-0.06), err(shape, delta=0.06)]
    assert min(focal) > 1.04 * true and min(alpha) > 1.3 * true, (true, focal, alpha)


def test_fisheye_sequence_masks_depth_and_camera(fisheye_seq):
    s = fisheye_seq
    assert s.depth_kind == "range" and s.valid.shape == (s.height, s.width)
    _, valid = s.camera.rays()
    assert np.array_equal(valid, s.valid)
    assert 0.6 < s.valid.mean() < 0.98                    # a circle spanning the width of a 4:3 image
    assert not s.valid[0, 0] and s.valid[s.height // 2, s.width // 2]
    assert (s.images[:, ~s.valid] == 0).all() and (s.depth[:, ~s.valid] == 0).all()
    d = s.depth[:, s.valid]
    sky = d == SKY_RANGE_M                                # the backdrop, at "infinity"
    assert np.isfinite(d).all() and d.min() > 1.0 and d[~sky].max() <= 90.0 + 1e-3 and 0.01 < sky.mean() < 0.5
    # Textured inside the circle (not a flat fill): most 8x8 blocks fully inside vary.
    g = s.images[0].astype(np.float32).mean(-1)
    H, W = g.shape
    blocks = g[:H // 8 * 8, :W // 8 * 8].reshape(H // 8, 8, W // 8, 8)
    inside = s.valid[:H // 8 * 8, :W // 8 * 8].reshape(H // 8, 8, W // 8, 8).all(axis=(1, 3))
    assert (blocks.std(axis=(1, 3))[inside] > 2.0).mean() > 0.9
    # The field of view really exceeds 180 degrees: the edge pixels of the middle row look backwards.
    rays, _ = s.camera.rays()
    mid = s.height // 2
    edge = int(np.flatnonzero(s.valid[mid])[0])
    assert rays[2, mid, edge] < 0


def test_fisheye_bag_carries_equidistant_fits_and_kitti_extras(tmp_path):
    bag = tmp_path / "fe.mcap"
    r = run_cli("synth", str(bag), "--camera-model", "ds", "--frames", "2", "--width", "96", "--height", "72",
                "--xi", "-0.1", "--alpha", "0.58", "--nominal-error", "0.1")
    assert r.returncode == 0, r.stderr
    assert "camera ds" in r.stdout and "xi=-0.1000" in r.stdout
    truth, nominal = read_camera_info(bag, TRUTH_TOPIC), read_camera_info(bag, INFO_TOPIC)
    assert truth["distortion_model"] == nominal["distortion_model"] == "equidistant" and len(truth["d"]) == 4
    cam = FisheyeCamera.default("ds", 96, 72, xi=-0.1, alpha=0.58)
    back = FisheyeCamera.from_camera_info(truth, "ds")    # the truth topic converts back to the native truth
    np.testing.assert_allclose(back.params, cam.params, rtol=5e-3, atol=5e-3)
    assert abs(abs(FisheyeCamera.from_camera_info(nominal, "ds").fx / cam.fx - 1) - 0.1) < 0.01
    frames = list(read_frames(bag))
    expected = generate("turns", 2, 0, 96, 72, camera_model="ds", xi=-0.1, alpha=0.58)
    assert all(np.array_equal(f.image, im) for f, im in zip(frames, expected.images))

    root = tmp_path / "k"
    from selfcal_ros.cli import main
    assert main(["synth", str(root), "--format", "kitti", "--camera-model", "ucm", "--frames", "1", "--width", "64",
                 "--height", "48"]) == 0
    doc = json.loads((root / "2020_09_13" / "calib_fisheye.json").read_text())
    assert doc["truth"]["model"] == "ucm" and "range" in doc["depth"]
    drive = root / "2020_09_13" / "2020_09_13_drive_0000_sync"
    valid = cv2.imread(str(drive / "image_02" / "valid.png"), cv2.IMREAD_UNCHANGED) > 0
    png = cv2.imread(str(drive / "proj_depth" / "groundtruth" / "image_02" / "0000000000.png"), cv2.IMREAD_UNCHANGED)
    assert (png[~valid] == 0).all() and (png[valid] > 256).all()


def test_fisheye_cli_rejects_parameters_of_other_models(tmp_path, capsys):
    from selfcal_ros.cli import main     # in-process: argument checks need no subprocess

    def fails(*args: str) -> str:
        assert main(["synth", str(tmp_path / "x.mcap"), "--frames", "1", "--width", "32", "--height", "24",
                     *args]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
        return err

    assert "fisheye" in fails("--alpha", "0.5")
    assert "ds" in fails("--camera-model", "ucm", "--xi", "0.1")
    assert "alpha" in fails("--camera-model", "ds", "--alpha", "1.5")
    assert not (tmp_path / "x.mcap").exists()

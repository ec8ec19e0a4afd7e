"""PinholeCamera, the pinhole CameraModel and camera_info YAML I/O."""
from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch
import yaml

from selfcal_ros.core.cameras.calib_file import read_camera_info_yaml, write_camera_info_yaml
from selfcal_ros.core.cameras.models import CameraModel, PinholeModel, get_camera_model
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.errors import UserError

CAM = PinholeCamera(640, 192, 370.0, 372.0, 320.5, 96.25)


def test_K_and_dict():
    assert np.array_equal(CAM.K, [[370.0, 0, 320.5], [0, 372.0, 96.25], [0, 0, 1]])
    assert CAM.as_dict() == {"fx": 370.0, "fy": 372.0, "cx": 320.5, "cy": 96.25}
    assert PinholeCamera.from_K(CAM.K, 640, 192) == CAM
    assert PinholeCamera.from_K(torch.tensor(CAM.K), 640, 192) == CAM


def test_scaled_keeps_pixel_centres():
    # A resize maps the image extent [-0.5, W - 0.5] onto [-0.5, W' - 0.5]; a 3D point must land on the same
    # relative position in both images.
    small = CAM.scaled(320, 96)
    assert small.fx == pytest.approx(185.0) and small.fy == pytest.approx(186.0)
    assert small.cx == pytest.approx((320.5 + 0.5) / 2 - 0.5)
    X = np.array([1.3, -0.4, 7.0])
    u, v = (CAM.K @ X)[:2] / X[2]
    us, vs = (small.K @ X)[:2] / X[2]
    assert (us + 0.5) == pytest.approx((u + 0.5) / 2) and (vs + 0.5) == pytest.approx((v + 0.5) / 2)
    back = small.scaled(640, 192)
    assert back.cx == pytest.approx(CAM.cx) and back.cy == pytest.approx(CAM.cy) and back.fx == pytest.approx(CAM.fx)


def test_scaled_matches_image_resize():
    # The camera model agrees with torch's area resize: a smooth blob centred on pixel u = 101 has its centroid
    # where scaled() maps that pixel (50.25, not 50.5 as K * 0.5 would say).
    u = torch.arange(320.0)
    img = torch.exp(-0.5 * ((u - 101.0) / 3.0) ** 2).expand(1, 1, 96, 320)
    small = torch.nn.functional.interpolate(img, (48, 160), mode="area")[0, 0]
    vv, uu = torch.meshgrid(torch.arange(48.0), torch.arange(160.0), indexing="ij")
    cu = float((small * uu).sum() / small.sum())
    cam = PinholeCamera(320, 96, 100, 100, 101.0, 40.0).scaled(160, 48)
    assert cu == pytest.approx(cam.cx)  # the principal point of the dot's position


def test_cropped():
    c = CAM.cropped(10, 20, 600, 160)
    assert (c.width, c.height, c.cx, c.cy, c.fx) == (600, 160, 310.5, 76.25, 370.0)


def test_camera_info_round_trip():
    info = CAM.to_camera_info(d=[0.1, -0.2, 0, 0, 0.01], frame_id="cam0")
    assert info["k"] == [370.0, 0.0, 320.5, 0.0, 372.0, 96.25, 0.0, 0.0, 1.0]
    assert info["p"][:4] == [370.0, 0.0, 320.5, 0.0] and info["p"][5:7] == [372.0, 96.25]
    assert info["width"] == 640 and info["frame_id"] == "cam0" and info["d"][1] == -0.2
    assert PinholeCamera.from_camera_info(info) == CAM
    # K missing (all zero, as some drivers send) -> P is used.
    info["k"] = [0.0] * 9
    assert PinholeCamera.from_camera_info(info) == CAM


@pytest.mark.parametrize("bad", [dict(fx=0.0), dict(fy=-3.0), dict(fx=math.nan), dict(cx=math.inf),
                                 dict(width=0), dict(height=-5)])
def test_invalid_values_refused(bad):
    fields = dict(width=640, height=192, fx=370.0, fy=370.0, cx=320.0, cy=96.0) | bad
    with pytest.raises(UserError):
        PinholeCamera(**fields)


def test_yaml_round_trip_ros_format(tmp_path):
    path = tmp_path / "cam.yaml"
    CAM.save_yaml(path, camera_name="front", d=[0.01, 0, 0, 0, 0])
    doc = yaml.safe_load(path.read_text())
    assert list(doc) == ["image_width", "image_height", "camera_name", "camera_matrix", "distortion_model",
                         "distortion_coefficients", "rectification_matrix", "projection_matrix"]
    assert doc["camera_matrix"] == {"rows": 3, "cols": 3, "data": [370.0, 0.0, 320.5, 0.0, 372.0, 96.25, 0.0, 0.0, 1.0]}
    assert doc["projection_matrix"]["rows"] == 3 and doc["projection_matrix"]["cols"] == 4
    assert doc["distortion_coefficients"] == {"rows": 1, "cols": 5, "data": [0.01, 0.0, 0.0, 0.0, 0.0]}
    assert doc["camera_name"] == "front" and doc["distortion_model"] == "plumb_bob"
    assert PinholeCamera.load_yaml(path) == CAM
    info = read_camera_info_yaml(path)
    assert info["camera_name"] == "front" and info["d"][0] == 0.01
    # no temporary files are left next to it
    assert [p.name for p in tmp_path.iterdir()] == ["cam.yaml"]


def test_yaml_reads_ros_calibration_file(tmp_path):
    # The layout camera_calibration writes (flow-style lists, extra whitespace).
    text = """image_width: 1242
image_height: 375
camera_name: kitti_02
camera_matrix:
  rows: 3
  cols: 3
  data: [721.5377, 0, 609.5593, 0, 721.5377, 172.854, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0, 0, 0, 0, 0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [721.5377, 0, 609.5593, 44.85728, 0, 721.5377, 172.854, 0.2163791, 0, 0, 1, 0.002745884]
"""
    p = tmp_path / "kitti.yaml"
    p.write_text(text)
    cam = PinholeCamera.load_yaml(p)
    assert (cam.width, cam.height, cam.fx, cam.cy) == (1242, 375, 721.5377, 172.854)


def test_atomic_overwrite(tmp_path):
    path = tmp_path / "cam.yaml"
    CAM.save_yaml(path)
    inode = os.stat(path).st_ino
    CAM.scaled(320, 96).save_yaml(path)
    assert PinholeCamera.load_yaml(path).width == 320
    assert os.stat(path).st_ino != inode  # replaced by rename, not rewritten in place
    with pytest.raises(UserError):  # an invalid calibration is never written
        write_camera_info_yaml(path, dict(CAM.to_camera_info(), k=[math.nan] * 9, p=[0.0] * 12))
    assert PinholeCamera.load_yaml(path).width == 320


@pytest.mark.parametrize("content", ["", "   \n", "image_width: 640\nimage_height: [", "- 1\n- 2\n",
                                     "image_width: 640\nimage_height: 192\n", "just text"])
def test_yaml_corrupt_empty_truncated(tmp_path, content):
    p = tmp_path / "bad.yaml"
    p.write_text(content)
    with pytest.raises(UserError):
        PinholeCamera.load_yaml(p)


def test_yaml_truncated_file(tmp_path):
    p = tmp_path / "cam.yaml"
    CAM.save_yaml(p)
    full = p.read_bytes()
    for cut in (len(full) // 3, len(full) // 2, len(full) - 40):
        p.write_bytes(full[:cut])
        with pytest.raises(UserError):
            PinholeCamera.load_yaml(p)


@pytest.mark.parametrize("data", [[0, 0, 320, 0, 370, 96, 0, 0, 1], [-370, 0, 320, 0, 370, 96, 0, 0, 1],
                                  [".nan", 0, 320, 0, 370, 96, 0, 0, 1], [370, 0, 320, 0, 370, 96]])
def test_yaml_invalid_matrix(tmp_path, data):
    p = tmp_path / "cam.yaml"
    p.write_text("image_width: 640\nimage_height: 192\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
                 f"  data: [{', '.join(str(x) for x in data)}]\n")
    with pytest.raises(UserError):
        PinholeCamera.load_yaml(p)


def test_yaml_missing_file(tmp_path):
    with pytest.raises(UserError, match="not found"):
        PinholeCamera.load_yaml(tmp_path / "nope.yaml")


def test_pinhole_model_project_unproject():
    model = get_camera_model("pinhole")
    assert isinstance(model, CameraModel) and isinstance(model, PinholeModel)
    params = torch.tensor([[370.0, 372.0, 320.5, 96.25]], dtype=torch.float64)
    X = torch.tensor([[[1.0, -2.0, 0.0], [0.5, 1.0, 0.3], [4.0, 8.0, -1.0]]], dtype=torch.float64)  # (1, 3, 3)
    pix, valid = model.project(X, params)
    assert valid.tolist() == [[[True, True, False]]]
    expect = (torch.from_numpy(CAM.K) @ X[0])[:2] / X[0, 2]
    assert torch.allclose(pix[0, :, :2], expect[:, :2])
    rays = model.unproject(pix, params)
    assert torch.allclose(rays[..., :2] * X[:, 2:3, :2], X[..., :2])
    inside = model.in_image(torch.tensor([[[-0.5, 639.5, -0.6, 10.0], [0.0, 191.5, 0.0, 192.0]]]), 640, 192)
    assert inside.tolist() == [[[True, True, False, False]]]
    # scale_params agrees with PinholeCamera.scaled
    s = model.scale_params(params, 0.5, 0.5)[0].tolist()
    small = CAM.scaled(320, 96)
    assert s == pytest.approx([small.fx, small.fy, small.cx, small.cy])


def test_unknown_camera_model():
    with pytest.raises(UserError, match="unknown camera model"):
        get_camera_model("fisheye9000")

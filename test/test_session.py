"""The node's ROS-free session pieces (selfcal_ros/session.py): the calibration file, driven without rclpy."""
from __future__ import annotations

import subprocess
import sys

from selfcal_ros.core.camera import PinholeCamera
from selfcal_ros.session import CalibrationStore, Resumed, parse_failpoints


def test_the_store_saves_resumes_and_sets_a_corrupt_file_aside(tmp_path):
    store = CalibrationStore(tmp_path / "cal" / "cam.yaml", camera_name="cam")
    assert store.resume() is None and store.write_problem() is None       # no file yet; the folder is made
    cam = PinholeCamera(640, 192, 400.0, 401.0, 320.5, 96.25)
    d = [-0.28, 0.07, 0.001, -0.002, 0.0]
    assert store.save(cam, d, "plumb_bob") is None
    got = store.resume()
    assert isinstance(got, Resumed) and got.camera == cam
    assert got.lens_info == {"d": d, "distortion_model": "plumb_bob"}
    store.path.write_text("{{{ not yaml")
    note = store.resume()
    assert isinstance(note, str) and "unusable" in note and "cam.yaml.corrupt" in note
    assert not store.path.exists() and store.path.with_name("cam.yaml.corrupt").read_text() == "{{{ not yaml"


def test_the_store_reports_what_it_cannot_do_as_text(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    store = CalibrationStore(blocker / "cam.yaml")                   # its folder is a file
    assert "not a directory" in store.write_problem()
    assert store.save(PinholeCamera(64, 32, 50.0, 50.0, 32.0, 16.0), [0.0] * 5, "plumb_bob").startswith(
        "cannot save calibration")
    ok = CalibrationStore(tmp_path / "cam.yaml")
    (tmp_path / ".cam.yaml.abc.tmp").write_text("partial")
    assert ok.clean_stale_temp() == ["removed .cam.yaml.abc.tmp, left by a save that was interrupted"]
    assert not list(tmp_path.glob(".cam.yaml.*.tmp"))


def test_parse_failpoints():
    assert parse_failpoints("worker_round:2, ingest:*,x") == {"worker_round": 2, "ingest": -1, "x": -1}


def test_the_session_imports_without_ros():
    code = "import sys, selfcal_ros.session; assert not any(m.split('.')[0] == 'rclpy' for m in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0

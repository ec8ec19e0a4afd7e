"""The node's persistence and services, each against a real node process in its own ROS_DOMAIN_ID:
resume a saved K on restart, set_camera_info replaces the reference (and is persisted), ~/reset returns to the
nominal, ~/save writes the file, a corrupt file is set aside, bad input is survived. A tiny random-weight model
stands in for the real one: none of this depends on what the model has learned."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from conftest import BIN, REPO, wait_for
from selfcal_ros.core.cameras.pinhole import PinholeCamera

HELPER = str(Path(__file__).with_name("ros_helper.py"))
NOMINAL = (640, 192, 420.0, 410.0, 300.0, 100.0)


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory) -> Path:
    """A random-weight checkpoint at 64x32: enough to run the node's image path, not to calibrate."""
    import torch

    from selfcal_ros.core.model import ModelConfig, SelfCalModel

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("model") / "tiny.pt"
    SelfCalModel(ModelConfig(width=64, height=32)).save_checkpoint(path, half=True)
    return path


# The node's main, with a Ctrl-C sent to itself while its executor is being built (the CI race of stop 31).
CTRL_C_IN_EXECUTOR_INIT = """
import os, signal, sys, time
from rclpy import executors
from selfcal_ros.node import main
built = executors.MultiThreadedExecutor.__init__
def init(self, *args, **kwargs):
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(1.0)
    built(self, *args, **kwargs)
executors.MultiThreadedExecutor.__init__ = init
sys.exit(main(["recalibrator", *sys.argv[1:]]))
"""


class Node:
    def __init__(self, env: dict, calib: Path, model: Path, *params: str, command: list[str] | None = None) -> None:
        args = [*(command or [str(BIN / "recalibrator")]),
                "--ros-args", "--params-file", str(REPO / "launch_configs" / "default.yaml"), "-p", "device:=cpu",
                "-p", f"calibration_file:={calib}", "-p", f"model_path:={model}",
                "-p", "net_width:=64", "-p", "net_height:=32", *[x for p in params for x in ("-p", p)]]
        self.proc = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def stop(self) -> str:
        self.proc.send_signal(signal.SIGINT)
        out, _ = self.proc.communicate(timeout=60)
        assert self.proc.returncode == 0, out
        assert "Traceback" not in out
        return out


class Listener:
    def __init__(self, env: dict, out: Path, nominal: tuple | None = None, seconds: float = 120) -> None:
        self.out = out
        extra = ["--info", *map(str, nominal)] if nominal else []
        self.proc = subprocess.Popen([sys.executable, HELPER, "listen", str(out), str(seconds), *extra], env=env)

    def infos(self) -> list[dict]:
        try:
            return json.loads(self.out.read_text())["infos"]
        except (OSError, ValueError):
            return []

    def wait_k(self, fx: float, after: int = 0, timeout: float = 60) -> dict:
        """The first CameraInfo with this fx among the messages after the first `after` ones."""
        return wait_for(lambda: next((i for i in self.infos()[after:] if abs(i["k"][0] - fx) < 1e-6), None),
                        timeout, what=f"CameraInfo with fx {fx}")

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=30)


def call(env: dict, *args: str) -> dict:
    out = subprocess.run([sys.executable, HELPER, *args], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_restart_resumes_saved_k_and_set_camera_info_replaces_reference(ros_env, tmp_path, tiny_model):
    calib = tmp_path / "cal.yaml"
    saved = PinholeCamera(640, 192, 377.5, 371.25, 311.0, 90.5)
    saved.save_yaml(calib, "camera")
    listener = Listener(ros_env, tmp_path / "l.json")
    node = Node(ros_env, calib, tiny_model)
    try:
        # Published at start-up, before any nominal or image: the resumed K.
        info = listener.wait_k(377.5)
        assert (info["width"], info["height"]) == (640, 192) and info["k"][4] == pytest.approx(371.25)
        res = call(ros_env, "set", "1280", "384", "800.0", "790.0", "640.0", "190.0")
        assert res["success"], res
        listener.wait_k(800.0)
        assert PinholeCamera.load_yaml(calib) == PinholeCamera(1280, 384, 800.0, 790.0, 640.0, 190.0)
        # An invalid external calibration is refused, the reference stays; so is a lens model the pinhole path
        # cannot hold, in one line.
        res = call(ros_env, "set", "1280", "384", "0.0", "790.0", "640.0", "190.0")
        assert not res["success"] and "refused" in res["message"]
        res = call(ros_env, "set", "1280", "384", "800.0", "790.0", "640.0", "190.0", "fov", "0.9")
        assert not res["success"] and "'fov' is not supported" in res["message"] and "\n" not in res["message"]
        res = call(ros_env, "set", "1280", "384", "800.0", "790.0", "640.0", "190.0", "plumb_bob", "-0.28", "0.07",
                   "0", "0", "-0.01")                   # a k3 (Cal3DS2 has none: the window adds the remainder)
        assert res["success"], res
        # A plumb_bob reference: K and D published together, and persisted with its D.
        d = ["-0.28", "0.07", "0.0002", "-0.0001", "0.0"]
        seen = len(listener.infos())
        res = call(ros_env, "set", "1280", "384", "800.0", "790.0", "640.0", "190.0", "plumb_bob", *d)
        assert res["success"], res
        info = listener.wait_k(800.0, after=seen)
        assert info["d"] == pytest.approx([float(x) for x in d])
        saved_d = yaml.safe_load(calib.read_text())["distortion_coefficients"]["data"]
        assert saved_d == pytest.approx([float(x) for x in d])
    finally:
        node.stop()
    seen = len(listener.infos())
    node = Node(ros_env, calib, tiny_model)
    try:
        info = listener.wait_k(800.0, after=seen)     # the restarted node resumes the external reference, D too
        assert info["d"] == pytest.approx([float(x) for x in d])
    finally:
        node.stop()
        listener.stop()


def test_ctrl_c_while_the_executor_is_built_ends_cleanly(ros_env, tmp_path, tiny_model):
    node = Node(ros_env, tmp_path / "cal.yaml", tiny_model, command=[sys.executable, "-c", CTRL_C_IN_EXECUTOR_INIT])
    out, _ = node.proc.communicate(timeout=120)          # the deferred Ctrl-C ends it: nobody else signals
    assert "calibration file" in out                     # start() ran to its end before the signal was taken
    assert node.proc.returncode == 0, out
    assert "Traceback" not in out and "Exception ignored" not in out, out


def test_refine_distortion_resumes_the_learned_D_and_a_nominal_D_does_not_replace_it(ros_env, tmp_path,
                                                                                      tiny_model):
    """With refine_distortion the D is learned: the saved file's D is resumed and published with its K, the
    nominal camera_info's other D (0.01, -0.02) only becomes the reference the bounds refer to, and ~/save writes
    the learned D back."""
    calib = tmp_path / "cal.yaml"
    learned = [-0.25, 0.06, 0.0, 0.0, 0.0]
    PinholeCamera(640, 192, 377.5, 371.25, 311.0, 90.5).save_yaml(calib, "camera", learned, "plumb_bob")
    listener = Listener(ros_env, tmp_path / "l.json", nominal=NOMINAL)
    node = Node(ros_env, calib, tiny_model, "refine_distortion:=true")
    try:
        first = listener.wait_k(377.5)
        assert first["d"] == pytest.approx(learned)
        # the node publishes again once the nominal arrives: still the learned D
        again = wait_for(lambda: [i for i in listener.infos() if abs(i["k"][0] - 377.5) < 1e-6][1:], 60,
                         what="a second CameraInfo after the nominal")
        assert again[0]["d"] == pytest.approx(learned)
        assert call(ros_env, "call", "save")["success"]
        assert yaml.safe_load(calib.read_text())["distortion_coefficients"]["data"] == pytest.approx(learned)
    finally:
        node.stop()
        listener.stop()


def test_reset_returns_to_nominal_and_save_writes_file(ros_env, tmp_path, tiny_model):
    calib = tmp_path / "cal.yaml"
    PinholeCamera(640, 192, 377.5, 371.25, 311.0, 90.5).save_yaml(calib, "camera")
    listener = Listener(ros_env, tmp_path / "l.json", nominal=NOMINAL)
    node = Node(ros_env, calib, tiny_model)
    try:
        listener.wait_k(377.5)
        res = call(ros_env, "call", "reset")
        assert res["success"], res
        info = listener.wait_k(420.0)
        assert info["d"] == pytest.approx([0.01, -0.02, 0.0, 0.0, 0.0])   # distortion passed through from nominal
        assert not calib.exists()                                     # a restart will not resume the old K
        res = call(ros_env, "call", "save")
        assert res["success"], res
        assert PinholeCamera.load_yaml(calib).fx == pytest.approx(420.0)
        # run-time parameters: a safe one changes, an out-of-range or read-only one is refused with a reason
        assert call(ros_env, "param", "steps_per_round", "5")["success"]
        res = call(ros_env, "param", "steps_per_round", "0")
        assert not res["success"] and "out of range" in res["message"]
        res = call(ros_env, "param", "net_width", "64")
        assert not res["success"] and "read-only" in res["message"]
    finally:
        node.stop()
        listener.stop()


def test_corrupt_calibration_file_is_set_aside(ros_env, tmp_path, tiny_model):
    calib = tmp_path / "cal.yaml"
    calib.write_text("image_width: 640\nimage_height: 192\ncamera_matrix: {rows: 3, cols: 3, data: [1, 2\n")
    listener = Listener(ros_env, tmp_path / "l.json", nominal=NOMINAL)
    node = Node(ros_env, calib, tiny_model)
    try:
        listener.wait_k(420.0)           # starts from the nominal
    finally:
        out = node.stop()
        listener.stop()
    assert "calibration file unusable" in out and ".corrupt" in out
    assert not calib.exists() and calib.with_name("cal.yaml.corrupt").exists()


def test_bad_input_is_logged_and_survived(ros_env, tmp_path, tiny_model):
    listener = Listener(ros_env, tmp_path / "l.json")
    node = Node(ros_env, tmp_path / "cal.yaml", tiny_model)
    try:
        res = subprocess.run([sys.executable, HELPER, "feed"], env=ros_env, capture_output=True, text=True,
                             timeout=120)
        assert res.returncode == 0, res.stderr
        listener.wait_k(400.0)                                        # the valid nominal, not the NaN one
        # images of another size: the K follows them (half size -> half fx)
        info = listener.wait_k(200.0, timeout=60)
        assert (info["width"], info["height"]) == (320, 96)
        assert info["k"][2] == pytest.approx((320 + 0.5) * 0.5 - 0.5)
        assert node.proc.poll() is None                               # alive
    finally:
        out = node.stop()
        listener.stop()
    assert "ignoring nominal camera_info" in out and "finite" in out
    assert "unsupported image encoding 'yuv422'" in out
    assert "image size changed 640x192 -> 320x96" in out
    assert "timestamp went backwards" in out

"""Fisheye cameras end to end: the gate on shape parameters, the OnlineCalibrator with true depth and pose, `selfcal
replay` of a fisheye bag, the node's equidistant CameraInfo / diagnostics / calibration YAML, and `selfcal train
--camera-model ds`. Every camera here is a Double Sphere (the issue's parking lens) unless the test says otherwise."""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from conftest import run_cli
from selfcal_ros.core.cameras.calib_file import read_camera_info_yaml
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.cameras.registry import camera_from_info
from selfcal_ros.core.cameras.fisheye import YAML_KEY, FisheyeCamera
from selfcal_ros.core.gate import ConfidenceGate, GateConfig, observability
from selfcal_ros.data.synthetic import generate

torch.set_num_threads(1)  # OpenMP spin-waits make 2 threads slower on a busy 2-core machine
EXC = {"yaw": 0.6, "pitch": 0.3}


def _with_shape(cam: FisheyeCamera, **shape: float) -> FisheyeCamera:
    values = {**cam.as_dict(), **shape}
    return FisheyeCamera.from_dict(cam.model, cam.width, cam.height, values, cam.fov_deg)


# -- gate ----------------------------------------------------------------------------------------------------------
def test_gate_observes_bounds_and_stabilises_shape_parameters_by_their_pixels():
    nominal = FisheyeCamera.default("ds", 256, 192)
    assert observability({"yaw": 0.0, "pitch": 0.0}, 0.2, True, ("xi", "alpha")) == \
        {"fx": False, "fy": False, "cx": False, "cy": False, "xi": False, "alpha": False}
    assert all(observability(EXC, 0.2, True, ("xi", "alpha")).values())

    gate = ConfidenceGate(GateConfig(stable_rounds=2), nominal)
    # No rotation: nothing observable, the shape too keeps the published value.
    d = gate.decide(_with_shape(nominal, alpha=0.62), nominal, {"yaw": 0.0, "pitch": 0.0}, lambda c: 1.0)
    assert not d.accepted and "not observable" in d.reason and d.proposal.as_dict()["alpha"] == 0.6
    # Implausible shape (0.3 absolute off the nominal's alpha): held whatever the loss says.
    gate.reset()
    d = gate.decide(_with_shape(nominal, alpha=0.95), nominal, EXC, lambda c: 0.0)
    assert not d.accepted and "implausible alpha" in d.reason
    # Stability in pixels: alpha 0.02 apart moves the image by ~6 px (~10 % of fx): unstable.
    gate.reset()
    gate.decide(_with_shape(nominal, alpha=0.60), nominal, EXC, lambda c: 1.0)
    d = gate.decide(_with_shape(nominal, alpha=0.62), nominal, EXC, lambda c: 1.0)
    assert not d.accepted and "unstable" in d.reason and d.spread > 0.05
    # Two stable rounds of a candidate that differs in shape only, and lowers the held-out loss: accepted with it.
    gate.reset()
    cand = _with_shape(nominal, xi=-0.19, alpha=0.605)
    for _ in range(2):
        d = gate.decide(cand, nominal, EXC, lambda c: 0.9 if c == cand else 1.0)
    assert d.accepted and isinstance(d.camera, FisheyeCamera) and d.camera == cand, d.reason
    assert {"xi", "alpha"} <= set(d.changed)
    # A shape change too small to move the image by min_change x fx is held as "no change".
    gate.reset()
    tiny = _with_shape(nominal, xi=-0.2 + 1e-5)
    for _ in range(2):
        d = gate.decide(tiny, nominal, EXC, lambda c: 0.0)
    assert not d.accepted and "within" in d.reason


# -- the online calibrator with true depth and pose ------------------------------------------------------------------
def _drive(params: dict, seq, nominal, loaded) -> tuple:
    """Replay's schedule over `seq` through calibrator_from_params, true depth (range) and pose given."""
    from selfcal_ros.loading import calibrator_from_params

    torch.manual_seed(0)
    cal = calibrator_from_params(params, nominal, loaded=loaded)
    ests = []
    for i in range(len(seq.images)):
        kept = cal.add_frame(float(seq.stamps[i]), seq.images[i], depth=seq.depth[i], T_world_cam=seq.poses[i])
        if kept and cal.ready() and cal.keyframes_since_round >= params["keyframes_per_round"]:
            ests.append(cal.run_round())
    for _ in range(params["idle_rounds"]):
        ests.append(cal.run_round())
    return cal, ests


@pytest.fixture(scope="module")
def random_nets():
    """Random-weight nets: with true depth and pose their outputs are replaced, so they only carry the API."""
    from selfcal_ros.core.model import ModelConfig, SelfCalModel
    from selfcal_ros.loading import LoadedModel

    torch.manual_seed(0)
    model = SelfCalModel(ModelConfig(width=64, height=64, encoder_width=0.25, scales=(0,)))
    return LoadedModel(model, torch.device("cpu"), None, "random")


def test_fisheye_calibrator_with_true_depth_and_pose_recovers_fx_from_a_10_percent_wrong_nominal(random_nets):
    from selfcal_ros.params import defaults

    seq = generate("turns", frames=14, seed=0, width=256, height=192, camera_model="ds", nominal_error=0.10)
    nominal = camera_from_info(seq.camera_info(nominal=True), "ds")     # the bag's equidistant info, converted
    assert abs(nominal.fx / seq.camera.fx - 1) == pytest.approx(0.10, abs=1e-3)
    # The photometric estimator: it uses the known poses as given and learns the shape parameters too (the bundle
    # estimator frees the poses and holds the shape by default; see test_bundle.py and the replay test below).
    params = {**defaults(), "camera_model": "ds", "net_width": 256, "net_height": 192, "device": "cpu",
              "steps_per_round": 12, "estimator": "photometric"}
    cal, ests = _drive(params, seq, nominal, random_nets)
    pub, true = cal.published, seq.camera
    assert isinstance(pub, FisheyeCamera) and pub.model == "ds" and (pub.width, pub.height) == (256, 192)
    assert any(e.accepted for e in ests), [e.reason for e in ests]
    assert set(ests[-1].observable) == {"fx", "fy", "cx", "cy", "xi", "alpha"} and all(ests[-1].observable.values())
    assert abs(pub.fx / true.fx - 1) < 0.015, (pub.params, true.params)
    assert abs(pub.cx - true.cx) < 1.0 and abs(pub.cy - true.cy) < 1.0, (pub.params, true.params)
    assert abs(pub.params[4] - true.params[4]) < 0.02 and abs(pub.params[5] - true.params[5]) < 0.01
    # The accepted estimates lowered the held-out loss, and the published form reproduces the native camera.
    assert all(e.loss_candidate < e.loss_published for e in ests if e.accepted)
    info, rms = pub.camera_info_and_residual()
    assert info["distortion_model"] == "equidistant" and len(info["d"]) == 4 and rms < 0.5


def test_fisheye_calibrator_refuses_a_pinhole_nominal(random_nets):
    from selfcal_ros.errors import UserError
    from selfcal_ros.loading import calibrator_from_params
    from selfcal_ros.params import defaults

    with pytest.raises(UserError, match="ds"):
        calibrator_from_params({**defaults(), "camera_model": "ds", "net_width": 64, "net_height": 64},
                               PinholeCamera(64, 64, 50.0, 50.0, 32.0, 32.0), loaded=random_nets)


# -- selfcal replay on a fisheye bag ----------------------------------------------------------------------------------
BUNDLED = Path(os.environ.get("SELFCAL_TEST_MODEL") or
               Path(__file__).resolve().parents[1] / "selfcal_ros" / "assets" / "default_model" / "model.pt")


@pytest.fixture(scope="module")
def fisheye_replay(tmp_path_factory) -> dict:
    """`selfcal synth --camera-model ds` (turns, 10 % wrong nominal) then `selfcal replay --camera-model ds`."""
    if not BUNDLED.is_file():
        pytest.skip(f"model not found at {BUNDLED}")
    tmp = tmp_path_factory.mktemp("fisheye_replay")
    bag, report = tmp / "ds.mcap", tmp / "ds.json"
    out = run_cli("synth", str(bag), "--camera-model", "ds", "--frames", "24", "--width", "320", "--height", "240",
                  "--nominal-error", "0.1")
    assert out.returncode == 0, out.stderr
    params = tmp / "params.yaml"
    # The fisheye launch profile at net 128x96 (its 256x192 suits 640x480 images; this bag is 320x240), which also
    # keeps this test ~30 s on 2 busy cores.
    profile = (Path(__file__).parents[1] / "launch_configs" / "fisheye.yaml").read_text()
    params.write_text(profile.replace("net_width: 256", "net_width: 128").replace("net_height: 192", "net_height: 96"))
    out = run_cli("replay", str(bag), "--report", str(report), "--params", str(params), "--camera-model", "ds",
                  "--model", str(BUNDLED), "--device", "cpu", "-q", timeout=400)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert "equidistant" in out.stdout
    return json.loads(report.read_text())


def test_fisheye_replay_reports_native_parameters_and_the_equidistant_fit(fisheye_replay):
    r = fisheye_replay
    assert r["camera_model"] == "ds" and r["rounds"] > 0
    for key in ("initial", "truth", "final"):
        assert {"fx", "fy", "cx", "cy", "xi", "alpha"} == set(r[key]), key
    assert r["truth"]["xi"] == pytest.approx(-0.2, abs=1e-4) and r["truth"]["alpha"] == pytest.approx(0.6, abs=1e-4)
    assert abs(r["initial_error"]["fx_pct"]) == pytest.approx(10.0, abs=0.1)
    assert {"xi_abs", "alpha_abs"} <= set(r["error"])
    eq = r["equidistant"]
    assert eq["distortion_model"] == "equidistant" and len(eq["d"]) == 4 and len(eq["k"]) == 9
    assert 0 <= eq["fit_rms_px"] < 0.5 and r["nominal_fit_rms_px"] < 0.5
    assert all("xi" in g["candidate"] for g in r["gate"]) and all(g["reason"] for g in r["gate"])


def test_fisheye_replay_with_the_bundled_model_ends_within_3_percent_on_fx(fisheye_replay):
    # The criterion (fx within 3 %) and, as for pinhole replays (test_replay.py), a principal point that
    # did not wander off: an fx that lands by chance while cx is 10 px off is not a calibration. With the bundle
    # estimator (shape held at the nominal's) this bag ends fx +0.97 %, cx +2.1 px, cy -0.7 px in ~27 s; the
    # photometric estimator held it at fx +10 % (the bundled model's depth and pose on a fisheye are too wrong).
    e = fisheye_replay["error"]
    assert abs(e["fx_pct"]) < 3.0 and abs(e["cx_px"]) < 5.0 and abs(e["cy_px"]) < 5.0, fisheye_replay["final"]


def test_replay_of_an_equidistant_bag_needs_a_fisheye_camera_model(tmp_path, capsys):
    from selfcal_ros.cli import main

    bag = tmp_path / "fe.mcap"
    assert main(["synth", str(bag), "--camera-model", "ucm", "--frames", "2", "--width", "64", "--height", "48"]) == 0
    capsys.readouterr()
    assert main(["replay", str(bag), "--report", str(tmp_path / "r.json"), "--device", "cpu", "-q"]) == 2
    err = capsys.readouterr().err
    assert "equidistant" in err and "--camera-model" in err and "Traceback" not in err
    assert not (tmp_path / "r.json").exists()


# -- the node ------------------------------------------------------------------------------------------------------
sys.path.insert(0, str(Path(__file__).parent))
from ros_helper import image_msg, in_process_node  # noqa: E402
from test_node_services import tiny_model  # noqa: E402,F401  (fixture)


def _info_msg(info: dict):
    from selfcal_ros.ros_convert import dict_to_camera_info

    return dict_to_camera_info(info, None, "cam")


def test_fisheye_node_publishes_equidistant_with_the_fit_residual_and_persists_native_parameters(
        ros_ctx, tiny_model, tmp_path):  # noqa: F811
    from builtin_interfaces.msg import Time
    from std_srvs.srv import Trigger

    seq = generate("turns", frames=10, seed=0, width=128, height=96, camera_model="ds", nominal_error=0.05)
    info = seq.camera_info(nominal=True)
    calib = tmp_path / "cal.yaml"
    params = {"model_path": str(tiny_model), "device": "cpu", "net_width": 64, "net_height": 64,
              "calibration_file": str(calib), "camera_model": "ds", "queue_size": 100,
              "min_keyframe_motion_px": 0.0}     # a wide lens at 64x64 moves < 1 px per frame: keep every frame
    node = in_process_node(ros_ctx, params)
    try:
        msg = _info_msg(info)
        msg.header.stamp = Time(sec=1)
        for _ in range(3):                         # repeated camera_info: converted once (cached), published once
            node._on_info(msg)
        assert len(node.sent) == 1
        sent = node.sent[0]
        assert sent.distortion_model == "equidistant" and len(sent.d) == 4
        assert isinstance(node.session.nominal, FisheyeCamera) and node.session.nominal.model == "ds"
        np.testing.assert_allclose(node.session.nominal.params, seq.camera_nominal.params, rtol=1e-4, atol=1e-4)
        _, _, values = node.diagnostics_values()
        assert values["camera_model"] == "ds" and values["distortion_model"] == "equidistant"
        assert 0 <= float(values["equidistant_fit_rms_px"]) < 0.5 and float(values["nominal_fit_rms_px"]) < 0.5
        assert float(values["xi"]) == pytest.approx(seq.camera_nominal.params[4], abs=1e-4)
        # Frames flow through the fisheye calibrator: a round runs and reports.
        for i in range(len(seq.images)):
            node._on_image(image_msg(seq.images[i], 1.0 + 0.1 * i))
        node.session.ingest_pending()
        assert node.session.calibrator is not None and node.session.calibrator.fisheye and node.session.calibrator.ready()
        ran = node.session.worker_step()
        assert ran and node.session.calibrator.rounds == 1 and node.session.reason
        # ~/save: a ROS camera_info YAML (equidistant K, D) with the native block beside it.
        res = node._srv_save(Trigger.Request(), Trigger.Response())
        assert res.success, res.message
    finally:
        node.destroy_node()
    ros_info = read_camera_info_yaml(calib)                 # the standard reader ignores the extra block
    assert ros_info["distortion_model"] == "equidistant" and len(ros_info["d"]) == 4
    doc = yaml.safe_load(calib.read_text())
    assert doc[YAML_KEY]["model"] == "ds" and set(doc[YAML_KEY]["params"]) == {"fx", "fy", "cx", "cy", "xi", "alpha"}
    # A restart resumes the native camera exactly (not a refit of the equidistant form).
    node2 = in_process_node(ros_ctx, params)
    try:
        assert node2.session.published == FisheyeCamera.load_yaml(calib, "ds")
        np.testing.assert_allclose(node2.session.published.params, [doc[YAML_KEY]["params"][k] for k in
                                                            ("fx", "fy", "cx", "cy", "xi", "alpha")], rtol=1e-12)
        assert node2.sent and node2.sent[0].distortion_model == "equidistant"
    finally:
        node2.destroy_node()


# -- calibration YAML ------------------------------------------------------------------------------------------------
def test_pinhole_calibration_yaml_still_loads_and_fisheye_yaml_round_trips(tmp_path):
    # A camera_calibration_parsers file as ROS writes it (plumb_bob), and one written by this package.
    ros = tmp_path / "ros.yaml"
    ros.write_text("image_width: 640\nimage_height: 480\ncamera_name: front\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
                   "  data: [500.0, 0.0, 319.5, 0.0, 501.0, 239.5, 0.0, 0.0, 1.0]\ndistortion_model: plumb_bob\n"
                   "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0.1, -0.2, 0.0, 0.0, 0.0]\n"
                   "rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n"
                   "projection_matrix:\n  rows: 3\n  cols: 4\n  data: [500.0, 0, 319.5, 0, 0, 501.0, 239.5, 0, 0, 0, 1, 0]\n")
    assert PinholeCamera.load_yaml(ros) == PinholeCamera(640, 480, 500.0, 501.0, 319.5, 239.5)
    pin = PinholeCamera(320, 96, 190.0, 188.0, 160.5, 48.2)
    pin.save_yaml(tmp_path / "pin.yaml")
    assert PinholeCamera.load_yaml(tmp_path / "pin.yaml") == pin
    assert YAML_KEY not in yaml.safe_load((tmp_path / "pin.yaml").read_text())
    # Fisheye: UCM and EUCM too (the DS case is in test_fisheye.py).
    for model in ("ucm", "eucm"):
        cam = _with_shape(FisheyeCamera.default(model, 160, 120, fov_deg=185.0), alpha=0.61)
        rms = cam.save_yaml(tmp_path / f"{model}.yaml")
        info = read_camera_info_yaml(tmp_path / f"{model}.yaml")
        assert info["distortion_model"] == "equidistant" and rms < 0.5
        back = FisheyeCamera.load_yaml(tmp_path / f"{model}.yaml", model)
        assert back == cam and back.fov_deg == 185.0
    # A pinhole file cannot silently start a fisheye calibrator.
    from selfcal_ros.errors import UserError
    with pytest.raises(UserError, match="equidistant"):
        FisheyeCamera.load_yaml(ros, "ds")


# -- training --------------------------------------------------------------------------------------------------------
def test_train_camera_model_ds_runs_on_synthetic_fisheye_data(tmp_path):
    from selfcal_ros.cli import main

    out = tmp_path / "run"
    assert main(["train", "--data", "synthetic", "--camera-model", "ds", "--motions", "turns", "--seeds", "0",
                 "--frames", "5", "--width", "64", "--height", "64", "--batch", "2", "--scales", "0",
                 "--encoder-width", "0.25", "--steps", "2", "--device", "cpu", "--no-progress", "--no-augment",
                 "--nominal-error", "0.05", "--out", str(out)]) == 0
    summary = json.loads((out / "train.json").read_text())
    assert summary["steps"] == 2 and {"xi", "alpha"} <= set(summary["camera"])
    assert all(np.isfinite(v) for v in summary["losses"].values())
    from selfcal_ros.core.model import SelfCalModel
    cam = SelfCalModel.load_checkpoint(out / "model.pt").camera()
    assert isinstance(cam, FisheyeCamera) and cam.model == "ds"


def test_train_camera_model_ds_from_an_equidistant_bag(tmp_path, capsys):
    """--data bag with a fisheye bag: its equidistant camera_info becomes the DS start (and the truth the DS
    truth); a pinhole run refuses the bag in one line."""
    from selfcal_ros.cli import main

    bag = tmp_path / "ds.mcap"
    assert main(["synth", str(bag), "--camera-model", "ds", "--frames", "5", "--width", "96", "--height", "64",
                 "--nominal-error", "0.05"]) == 0
    out = tmp_path / "run"
    common = ["train", "--data", "bag", "--bags", str(bag), "--width", "64", "--height", "64", "--batch", "2",
              "--scales", "0", "--encoder-width", "0.25", "--steps", "2", "--device", "cpu", "--no-progress",
              "--no-augment", "--out", str(out)]
    capsys.readouterr()
    assert main(common) == 2
    err = capsys.readouterr().err
    assert "equidistant" in err and "--camera-model" in err and "Traceback" not in err
    assert main(common + ["--camera-model", "ds"]) == 0
    summary = json.loads((out / "train.json").read_text())
    assert summary["steps"] == 2 and {"xi", "alpha"} <= set(summary["camera"])
    from selfcal_ros.core.model import SelfCalModel
    cam = SelfCalModel.load_checkpoint(out / "model.pt").camera()
    assert isinstance(cam, FisheyeCamera) and cam.model == "ds"

"""refine_distortion: k1, k2 estimated with K (core/distortion.DistortedPinhole, the window's Cal3DS2 with k1, k2
free), gated by the pixels they move the image rim, published and persisted as the CameraInfo D."""
from __future__ import annotations

import math

import numpy as np
import pytest

from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.cameras.distorted import DistortedPinhole, LensDistortion
from selfcal_ros.core.gate import ConfidenceGate, GateConfig
from selfcal_ros.data.synthetic import generate
from test_node_services import tiny_model  # noqa: F401  (fixture)

LENS = LensDistortion("plumb_bob", (-0.28, 0.07, 0.0, 0.0, 0.0))
CAM = PinholeCamera(640, 192, 372.0, 372.0, 319.5, 95.5)


def test_a_lens_camera_keeps_its_D_at_every_size_and_measures_a_D_change_in_rim_pixels():
    cam = DistortedPinhole.of(CAM, LENS)
    big = cam.scaled(1280, 384)
    assert isinstance(big, DistortedPinhole) and big.lens == LENS and big.pinhole == CAM.scaled(1280, 384)
    assert cam.as_dict() == {**CAM.as_dict(), "k1": -0.28, "k2": 0.07}
    moved = cam.with_values({"k1": -0.27, "fx": 380.0})
    assert moved.lens.coeffs == (-0.27, 0.07, 0.0, 0.0, 0.0) and moved.fx == 380.0 and moved.cx == CAM.cx
    assert cam.shape_distance_px(cam) == 0.0 and CAM.shape_distance_px(CAM) == 0.0
    # A k1 change of 0.01 moves the image corner by f r (0.01 r^2) at the corner's undistorted radius r.
    lens_only = cam.with_values({"k1": -0.27})
    shift = cam.shape_distance_px(lens_only)
    x = np.linalg.solve(CAM.K, np.r_[LENS.undistort(np.array([[0.0, 0.0]]), CAM.K)[0], 1.0])
    r = math.hypot(x[0], x[1])
    assert shift == pytest.approx(372.0 * r * 0.01 * r * r, rel=0.1)
    assert shift == pytest.approx(lens_only.shape_distance_px(cam), rel=0.1)
    # The rim 1-sigma of a (k1, k2) covariance is the linear version of the same displacement.
    assert cam.radial_sigma_px(np.diag([1e-4, 0.0])) == pytest.approx(shift, rel=0.1)


def test_the_gate_moves_k1_k2_only_beyond_their_rim_sigma_and_keeps_the_rest_of_D():
    """k1, k2 are shape parameters for the gate: a candidate lens within its 1-sigma (in rim pixels) of the
    published one is not taken; one well beyond it is, after the stability rounds and the A/B test. The focal and
    the lens were estimated together, so a focal beyond its sigma takes its lens along: never a focal fitted to
    one lens published with another (measured with refine from a 15 % focal and a 30 % k1 before this rule: the
    focal alone left the nominal at 2.5 sigma, the lens not, fx +6.2 %)."""
    published = DistortedPinhole.of(CAM, LensDistortion("plumb_bob", (-0.196, 0.07, 1e-4, 0.0, 0.0)))
    obs = {n: True for n in ("fx", "fy", "cx", "cy", "k1", "k2")}
    sigma = {"fx": 1.0, "fy": 1.0, "cx": 1.0, "cy": 1.0, "k1": 2.0, "k2": 2.0}

    def decide(candidate):
        gate = ConfidenceGate(GateConfig(), published)
        loss = lambda c: abs(c.lens.coeffs[0] + 0.28) + 0.01     # noqa: E731  (the true k1 scores best)
        return [gate.decide(candidate, published, {"yaw": 1.0, "pitch": 0.3}, loss, observed=obs,
                            sigma_px=sigma) for _ in range(3)][-1]

    near = published.with_values({"k1": -0.1965})
    d = decide(near)
    assert d.proposal.lens == published.lens and published.shape_distance_px(near) < 2.0
    focal = published.with_values({"k1": -0.1965, "fx": 380.0, "fy": 380.0})
    d = decide(focal)
    assert d.proposal.fx == 380.0 and d.proposal.lens == focal.lens, d.reason
    far = published.with_values({"k1": -0.28, "k2": 0.072})
    d = decide(far)
    assert d.accepted and "k1" in d.changed and published.shape_distance_px(far) > 20.0
    assert d.camera.lens.coeffs == (-0.28, 0.072, 1e-4, 0.0, 0.0)        # p1 rides along, held


def test_exact_tracks_bring_a_30_percent_wrong_k1_and_a_15_percent_wrong_focal_back_together():
    from selfcal_ros.core.calib.tracks import FrameTracks, WindowTracker
    from selfcal_ros.core.calib.window_ba import CalKind, WindowBundle, WindowConfig
    from test_window import _exact_tracks

    seq = generate("turns", 30, 0, 640, 192)
    K = seq.K
    start = PinholeCamera(640, 192, 1.15 * K[0, 0], 1.15 * K[1, 1], K[0, 2] - 6, K[1, 2] + 3)
    raw = WindowTracker(window=64)
    for f in _exact_tracks(seq, 0.0, np.random.default_rng(0)).frames:
        raw.frames.append(FrameTracks(f.kf, f.stamp, f.ids, LENS.distort(f.pts, K).astype(np.float32)))
    ba = WindowBundle(start, WindowConfig(iterations=40), kind=CalKind(LENS.with_radial(0.7 * -0.28, 0.07), True))
    for _ in range(3):
        r = ba.solve(raw, lambda kf, pts: np.full(len(pts), 15.0), {f.kf for f in raw.frames})
        assert r.ok, r.reason
    assert abs(r.camera.fx / K[0, 0] - 1) < 2e-3 and abs(r.camera.cx - K[0, 2]) < 0.5, r.camera
    assert abs(r.lens.coeffs[0] + 0.28) < 2e-3 and abs(r.lens.coeffs[1] - 0.07) < 5e-3, r.lens
    assert r.lens_cov.shape == (2, 2) and 0 < r.lens_cov[0, 0] < 1e-4


def _refine_replay(seq, tmp_path) -> dict:
    """`selfcal replay` report of `seq` (rendered through LENS) with its nominal k1 30 % off (-0.196) and
    refine_distortion on (test_window's window-estimator parameters, the learned path off)."""
    import yaml

    from selfcal_ros.data.synthetic import write_bag
    from test_window import _params, _replay

    seq.distortion_nominal = LENS.with_radial(0.7 * -0.28, 0.07)
    bag = write_bag(seq, tmp_path / "r.mcap")
    params = _params(tmp_path)
    doc = yaml.safe_load(params.read_text())
    doc["recalibrator"]["ros__parameters"]["refine_distortion"] = True
    params.write_text(yaml.safe_dump(doc))
    return _replay(bag, tmp_path, params)


def test_replay_refines_a_30_percent_wrong_k1_and_publishes_it_as_D(tmp_path):
    """Raw frames through k1 -0.28, k2 0.07 (turns, seed 0, 60 frames, 640x192); the nominal K true, its k1 -0.196.
    Measured: k1 +0.0004, k2 -0.0004 from the truth; fx +1.07 % (accepted with k1 at round 10, within its
    inflated 1-sigma of ~1.2 %: the focal and the radial terms move together), cx and cy kept. Issue 17's bar is
    fx <= 1 %: not met on this case since 737fb0a (the LK window scaled to the image; fx was kept at 0 before, and
    the window estimate alone improved, +1.62 -> +0.55 %, bench/NOTES.md session 15). With the focal 15 % off as
    well, bench/results/distortion.json: k1 within 0.0053, fx -0.08..+1.46 % (at 640x192 within 1 % on 7 of 10
    seeds; at 1242x375 the next test asserts the bar). The report's D is the refined one."""
    r = _refine_replay(generate("turns", 60, 0, 640, 192, distortion=LENS), tmp_path)
    e = r["error"]
    assert abs(e["k1_abs"]) < 0.02 and r["initial_error"]["k1_abs"] == pytest.approx(0.084), e
    assert abs(e["fx_pct"]) < 1.5 and abs(e["fy_pct"]) < 1.5, e
    assert any(g["accepted"] and "k1" in g["reason"] for g in r["gate"])
    assert r["distortion"]["d"][:2] == pytest.approx([r["final"]["k1"], r["final"]["k2"]])
    assert r["distortion"]["d"][2:] == [0.0, 0.0, 0.0]


def test_replay_at_kitti_size_brings_a_30_percent_wrong_k1_and_a_15_percent_wrong_focal_within_issue_17s_bar(
        tmp_path):
    """Issue 17's refine bar where the data can meet it: raw frames through k1 -0.28, k2 0.07 (turns, seed 21, 60
    frames, 1242x375), the nominal's focal 15 % long and its k1 -0.196, the principal point true. k1 within 0.02
    and fx within 1 %. Measured: fx -0.08 %, k1 +0.0007 (bench/results/distortion.json, the same case through
    bench_distortion.py); six fresh seeds (23-28, bench/results/history/s36_refine_1242.json) fx -0.30..+0.43 %,
    k1 within 0.0017. At 640x192 the focal's 1-sigma with k1 free is ~0.5-1.2 %, so there the 1 % bar is one to two
    sigmas (7 of 10 seeds; the 640 case above asserts 1.5 %)."""
    from test_window import _never_worse

    seq = generate("turns", 60, 21, 1242, 375, distortion=LENS)
    seq.K_nominal = seq.K.copy()
    seq.K_nominal[0, 0] *= 1.15
    seq.K_nominal[1, 1] *= 1.15
    r = _refine_replay(seq, tmp_path)
    e = r["error"]
    assert r["initial_error"]["fx_pct"] == pytest.approx(15.0) and r["initial_error"]["k1_abs"] == pytest.approx(0.084)
    assert abs(e["k1_abs"]) < 0.02 and abs(e["fx_pct"]) < 1.0 and abs(e["fy_pct"]) < 1.0, e
    assert abs(e["cx_px"]) < 2.0 and abs(e["cy_px"]) < 2.0, e
    _never_worse(r)
    assert r["distortion"]["d"][:2] == pytest.approx([r["final"]["k1"], r["final"]["k2"]])


def test_the_node_diagnostics_carry_the_refined_lens_stability_in_rim_pixels(ros_ctx, tiny_model, tmp_path):
    """A refine_distortion node's /diagnostics values: the candidate lens' shift against the published one, the
    lens' spread over the stable rounds and its 1-sigma, each in px at the image rim, from the last round (turns
    through k1 -0.28, nominal k1 30 % off). Without refine_distortion the keys are absent."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from ros_helper import image_msg, in_process_node, info_msg

    from selfcal_ros.session.runtime import LENS_DIAGNOSTICS

    seq = generate("turns", 24, 0, 320, 96, distortion=LENS)
    K = seq.K
    info = info_msg(320, 96, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    info.d = [0.7 * -0.28, 0.07, 0.0, 0.0, 0.0]
    values = {}
    for refine in (True, False):
        node = in_process_node(ros_ctx, {"model_path": str(tiny_model), "device": "cpu", "net_width": 64,
                                         "net_height": 64, "calibration_file": str(tmp_path / f"{refine}.yaml"),
                                         "queue_size": 1000, "refine_distortion": refine})
        try:
            node._on_info(info)
            for i, im in enumerate(seq.images):
                node._on_image(image_msg(im, 1.0 + 0.1 * i))
                node.session.ingest_pending()
                node.session.worker_step()
            assert node.session.calibrator.rounds > 0 and node.session.callback_errors == 0 and node.session.frame_errors == 0
            values[refine] = node.diagnostics_values()[2]
        finally:
            node.destroy_node()
    lens = {k: float(values[True][k]) for k in LENS_DIAGNOSTICS}
    assert all(math.isfinite(v) and v >= 0 for v in lens.values()), lens
    assert lens["sigma_k1_px"] > 0 and lens["lens_shift_px"] > 0, lens
    assert float(values[True]["k1"]) == pytest.approx(0.7 * -0.28)    # nothing accepted: the published k1
    assert not set(LENS_DIAGNOSTICS) & set(values[False]) and "k1" not in values[False]

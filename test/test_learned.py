"""The learned path (issue 16): the IntrinsicNet and the pose net take gradient steps in every default round, on the
photometric loss plus the window's tracked corners, and their K is a second estimate the gate cross-checks."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from selfcal_ros.core.calib.learned import (Corners, bundle_rotations, corner_reprojection, disagreement,
                                            learned_sigma, triplet_corners)
from selfcal_ros.core.calib.tracks import FrameTracks, WindowTracker
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.gate import HoldReason
from test_node_services import tiny_model  # noqa: F401  (fixture)


def _scene(K: np.ndarray, T: np.ndarray, n: int = 50, seed: int = 0) -> Corners:
    """n corners of a random scene seen by a camera K, and again after the motion T_src_cur."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform([20, 10], [300, 86], (n, 2))
    z = rng.uniform(4.0, 30.0, n)
    X = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], 1)
    Xs = X @ T[:3, :3].T + T[:3, 3]
    src = np.stack([K[0, 0] * Xs[:, 0] / Xs[:, 2] + K[0, 2], K[1, 1] * Xs[:, 1] / Xs[:, 2] + K[1, 2]], 1)
    f = lambda a: torch.from_numpy(a).float()  # noqa: E731
    return Corners(f(uv), f(src), f(z))


def _yaw(deg: float, t: tuple = (0.1, 0.0, 0.5)) -> np.ndarray:
    a = math.radians(deg)
    T = np.eye(4)
    T[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
    T[:3, 3] = t
    return T


def test_corner_reprojection_is_zero_at_the_true_K_and_grows_with_a_focal_error():
    K = np.array([[250.0, 0, 160], [0, 250, 48], [0, 0, 1]])
    T = _yaw(3.0)
    c = _scene(K, T)
    Kt = torch.from_numpy(K).float().requires_grad_(True)
    at_truth = corner_reprojection(c, torch.from_numpy(T).float(), Kt)
    assert float(at_truth.detach()) < 1e-6
    wrong = torch.from_numpy(np.diag([1.1, 1.1, 1.0]) @ K).float().requires_grad_(True)
    off = corner_reprojection(c, torch.from_numpy(T).float(), wrong)
    assert float(off.detach()) > 0.05
    off.backward()
    assert float(wrong.grad[0, 0]) > 0          # a too long focal is pushed down


def test_triplet_corners_match_track_ids_and_leave_out_rejected_tracks():
    tracker = WindowTracker()
    pts = np.array([[10.0, 10.0], [100.0, 50.0], [200.0, 100.0], [300.0, 150.0]] * 3, np.float32)
    pts += np.arange(len(pts), dtype=np.float32)[:, None]
    ids = np.arange(len(pts))
    for kf in (4, 5, 6):
        tracker.frames.append(FrameTracks(kf, 0.1 * kf, ids.copy(), pts + kf))
    tracker.rejected.add(3)
    depth = torch.full((1, 96, 320), 7.0)
    got = triplet_corners(tracker, (4, 5, 6), depth, (192, 640), min_corners=8)
    assert got is not None
    prev, nxt = got
    assert len(prev.cur) == len(pts) - 1                       # track 3 rejected
    # tracking size 640x192 -> net 320x96, pixel centres kept: (p + 0.5) / 2 - 0.5
    keep = ids != 3
    np.testing.assert_allclose(prev.cur.numpy(), (pts[keep] + 5 + 0.5) / 2 - 0.5, atol=1e-4)
    np.testing.assert_allclose(nxt.src.numpy(), (pts[keep] + 6 + 0.5) / 2 - 0.5, atol=1e-4)
    assert torch.allclose(prev.depth, torch.tensor(7.0))
    assert triplet_corners(tracker, (4, 5, 7), depth, (192, 640)) is None   # keyframe 7 has no tracks


def test_bundle_rotations_state_the_motion_as_the_pose_net_does():
    T_w = {1: np.eye(4), 2: np.linalg.inv(_yaw(2.0)), 3: np.linalg.inv(_yaw(5.0))}   # T_world_cam
    rows = bundle_rotations(T_w, (1, 2, 3))
    # T_cur_prev = inv(T_w_cur) T_w_prev: the camera turned 2 deg, then 3 more
    assert rows.shape == (2, 3)
    np.testing.assert_allclose(np.degrees(rows[:, 1].numpy()), [2.0, 3.0], atol=1e-4)
    assert bundle_rotations(T_w, (1, 2, 4)) is None


def test_disagreement_allows_a_lagging_learned_focal_and_flags_one_beyond_the_move():
    # published 115 px, geometric 100 px (sigma 0.5 %), learned sigma 5 %
    between = disagreement(108.0, 0.05, 115.0, 100.0, 0.005)
    assert between == 0.0                                        # on its way from the published K
    beyond = disagreement(80.0, 0.05, 115.0, 100.0, 0.005)
    assert beyond == pytest.approx(20.0 / (100.0 * math.hypot(0.05, 0.005)))
    assert disagreement(125.0, 0.05, 115.0, 100.0, 0.005) > 1.9   # the other way


def test_learned_sigma_is_infinite_until_three_rounds_and_never_below_the_floor():
    assert learned_sigma([100.0, 101.0], 0.05, 0.005) == (math.inf, False)
    sigma, settled = learned_sigma([100.0, 100.3, 100.1], 0.05, 0.005)
    assert sigma == 0.05 and settled
    sigma, settled = learned_sigma([80.0, 90.0, 100.0, 110.0], 0.05, 0.005)
    assert sigma > 0.1 and not settled


def test_a_learned_focal_moving_a_percent_a_round_has_not_settled():
    """Adam's steps at full speed (corner seed 6: +1 % a round): inside the sigma floor, but still moving."""
    sigma, settled = learned_sigma([100.0, 101.0, 102.0, 103.0, 104.0], 0.05, 0.005)
    assert sigma == 0.05 and not settled
    assert learned_sigma([100.0, 101.0, 102.0, 103.0, 104.0], 0.05, 0.03)[1]     # a looser tolerance: settled


@pytest.fixture(scope="module")
def turned():
    """A default (window) calibrator over 30 frames of synthetic turns at 640x192 from a 15 % wrong nominal."""
    from selfcal_ros.data.synthetic import generate
    from selfcal_ros.loading import calibrator_from_params
    from selfcal_ros.params import defaults

    seq = generate("turns", 30, 4, 640, 192, nominal_error=0.15)
    K = seq.K_nominal
    nominal = PinholeCamera(640, 192, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    cal = calibrator_from_params({**defaults(), "device": "cpu"}, nominal)
    for i, image in enumerate(seq.images):
        cal.add_frame(0.1 * i, image)
    return cal, seq


def test_a_default_round_steps_the_intrinsic_and_pose_nets_and_the_loss_on_the_buffer_falls(turned):
    cal, seq = turned
    assert cal.estimator == "window" and cal.config.learn_online
    cal.set_option(learn_online=False)
    first = cal.run_round()                     # the window's tracks and poses, no step yet
    assert cal.net_steps == 0 and first.learned is None
    cal.set_option(learn_online=True)
    train = list(cal.buffer.train())
    before = cal.learned_loss(train)
    raw0 = {n: p.detach().clone() for n, p in cal.intrinsics.raw.items()}
    dec0 = [p.detach().clone() for p in cal.decoder.parameters()]
    rounds = [cal.run_round() for _ in range(6)]
    after = cal.learned_loss(train)
    steps = sum(r.learned is not None for r in rounds) * cal.config.learn_steps
    assert steps > 0 and cal.net_steps == steps
    assert not torch.equal(raw0["fx"], cal.intrinsics.raw["fx"].detach())
    assert any(not torch.equal(a, b.detach()) for a, b in zip(dec0, cal.decoder.parameters()))
    assert after < before, (before, after)
    # the learned focal moves from the nominal's +15 % toward the truth; each round reports both estimates
    est = rounds[-1]
    truth_fx = seq.K[0, 0]
    assert est.learned.camera.fx < 1.14 * truth_fx
    assert math.isfinite(est.learned.sigma_rel) and est.learned.steps == steps


def test_a_disagreeing_learned_focal_holds_an_accept_and_says_why(turned):
    cal, _ = turned
    from dataclasses import replace as dc_replace

    est = cal.run_round()
    decision = est.decision
    published = est.published
    # a geometric accept moving the focal 5 % down, and a learned focal 30 % up: beyond the move by far
    proposal = published.pinhole.scaled(published.width, published.height)
    proposal = PinholeCamera(proposal.width, proposal.height, proposal.fx * 0.95, proposal.fy * 0.95, proposal.cx,
                             proposal.cy)
    accept = dc_replace(decision, accepted=True, camera=proposal, code=HoldReason.ACCEPTED)
    learned = dc_replace(est.learned, camera=PinholeCamera(proposal.width, proposal.height, published.fx * 1.3,
                                                           published.fy * 1.3, published.cx, published.cy),
                         sigma_rel=0.05, settled=True)
    held = cal.learning.cross_check(accept, learned, 0.005 * proposal.fx, published)
    assert not held.accepted and held.code is HoldReason.DISAGREEMENT
    assert held.camera == published and "learned K" in held.reason and "geometric K" in held.reason
    on_its_way = dc_replace(learned, camera=PinholeCamera(proposal.width, proposal.height, published.fx * 0.97,
                                                          published.fy * 0.97, published.cx, published.cy))
    assert cal.learning.cross_check(accept, on_its_way, 0.005 * proposal.fx, published) is accept
    running = dc_replace(learned, settled=False)         # as far off, but still moving: says no minimum yet
    assert cal.learning.cross_check(accept, running, 0.005 * proposal.fx, published) is accept


def test_the_node_diagnostics_carry_the_learned_K_and_the_network_steps(ros_ctx, tiny_model, tmp_path):
    """A default node's /diagnostics after its rounds: the learned fx .. cy, its 1-sigma, and net_steps."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from ros_helper import image_msg, in_process_node, info_msg

    from selfcal_ros.data.synthetic import generate

    seq = generate("turns", 24, 0, 320, 96, nominal_error=0.1)
    K = seq.K_nominal
    node = in_process_node(ros_ctx, {"model_path": str(tiny_model), "device": "cpu", "net_width": 64,
                                     "net_height": 64, "calibration_file": str(tmp_path / "c.yaml"),
                                     "queue_size": 1000})
    try:
        node._on_info(info_msg(320, 96, K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
        for i, im in enumerate(seq.images):
            node._on_image(image_msg(im, 1.0 + 0.1 * i))
            node.session.ingest_pending()
            node.session.worker_step()
        cal = node.session.calibrator
        values = node.diagnostics_values()[2]
    finally:
        node.destroy_node()
    assert cal.net_steps > 0 and int(values["net_steps"]) == cal.net_steps
    learned = {n: float(values[f"learned_{n}"]) for n in ("fx", "fy", "cx", "cy")}
    assert all(math.isfinite(v) and v > 0 for v in learned.values()), learned
    assert learned["fx"] != pytest.approx(K[0, 0], abs=1e-3)          # it moved from the nominal it started at
    assert float(values["learned_sigma_fx_pct"]) >= 100 * cal.config.learned_sigma_floor


def test_a_pose_net_with_a_flipped_yaw_sign_runs_the_learned_focal_off_and_publishes_nothing_worse(tmp_path):
    """The bundled model with its pose net's yaw output negated (the last conv's yaw row), replayed over synthetic
    turns (seed 0, 640x192, 15 % wrong nominal). The learned focal runs off, the report shows it, and nothing
    published is worse than the nominal; a round the learned focal vetoes (HoldReason.DISAGREEMENT) says both
    estimates. Measured: before session 31 the window accepted late, the learned focal settled at -18.7 % and the
    rounds whose geometric K would stand held with DISAGREEMENT. With the refinement at 640 px the window accepts
    from round 9; the learned path restarts from each published K and drifts from it (measured: +8.2 % off the
    last published fx by the last round, +8.4 % off the truth; unflipped, on the same bag, it ends at -0.56 %,
    0.8 % off the published fx: bench/results/learned.json), still moving, so it vetoes nothing (a moving learned
    focal has no minimum to argue from). The rule's own test:
    test_a_disagreeing_learned_focal_holds_an_accept_and_says_why."""
    import json

    import yaml

    from conftest import run_cli
    from selfcal_ros.assets_path import default_model_path
    from selfcal_ros.core.model import SelfCalModel
    from selfcal_ros.data.synthetic import generate, write_bag
    from test_window import REPO, _never_worse

    model = SelfCalModel.load_checkpoint(default_model_path())
    with torch.no_grad():
        model.pose_net.decoder.pose2.weight[1].neg_()
        model.pose_net.decoder.pose2.bias[1].neg_()
    model.save_checkpoint(tmp_path / "flipped.pt", half=True)
    bag = write_bag(generate("turns", 60, 0, 640, 192, nominal_error=0.15), tmp_path / "b.mcap")
    doc = yaml.safe_load((REPO / "launch_configs" / "synthetic.yaml").read_text())
    doc["recalibrator"]["ros__parameters"]["model_path"] = str(tmp_path / "flipped.pt")
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(doc))
    out = run_cli("replay", str(bag), "--report", str(tmp_path / "r.json"), "-q", "--device", "cpu", "--params",
                  str(tmp_path / "p.yaml"), timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads((tmp_path / "r.json").read_text())
    held = [g for g in r["gate"] if g["code"] == HoldReason.DISAGREEMENT.value]
    assert all("learned K" in g["reason"] and "geometric K" in g["reason"] for g in held)
    truth_fx = r["truth"]["fx"]
    assert all(abs(g["learned"]["fx"] / truth_fx - 1) > 0.1 for g in held)   # a veto only where it ran off
    assert r["net_steps"] > 0 and all(g["learned"] is not None for g in r["gate"][-5:])
    drift = r["gate"][-1]["learned"]["fx"] / r["published"][-1]["fx"] - 1      # the fault, as the report shows it
    assert abs(drift) > 0.05, [g["learned"]["fx"] for g in r["gate"]]
    assert any(g["accepted"] for g in r["gate"])
    _never_worse(r)


def test_online_adaptation_on_real_kitti_frames_lowers_the_held_out_photometric_loss(kitti_drive):
    """The 78 shared real KITTI frames (a straight road, 1242x375) from their true K: six default rounds. The
    window's rotation does not excite K, so the IntrinsicNet holds it, and the pose net adapts to the real motion.
    On the held-out triplets (never trained on) the nets' photometric loss falls: measured 0.0841 -> 0.0800
    (-4.9 %) in six rounds; nothing is published."""
    from selfcal_ros.data.kitti import load_drive, load_image
    from selfcal_ros.loading import calibrator_from_params
    from selfcal_ros.params import defaults

    drive = load_drive(kitti_drive)
    K = drive.K
    nominal = PinholeCamera(drive.width, drive.height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    cal = calibrator_from_params({**defaults(), "device": "cpu"}, nominal)
    for path, stamp in zip(drive.image_paths, drive.stamps_ns):
        cal.add_frame(stamp * 1e-9, load_image(path))
    held = cal.buffer.held_out(100)
    assert len(held) >= 3 and not set(map(id, held)) & set(map(id, cal.buffer.train()))
    before = cal.learned_photometric_loss(held)
    rounds = [cal.run_round() for _ in range(6)]
    after = cal.learned_photometric_loss(held)
    assert after < 0.975 * before, (before, after)
    assert cal.net_steps == 6 * cal.config.learn_steps
    assert all(not r.accepted for r in rounds) and cal.published == nominal
    assert rounds[-1].learned.camera.fx == pytest.approx(K[0, 0], rel=1e-5)   # not excited: K held


def test_device_auto_is_cuda_when_present_and_cpu_otherwise():
    from selfcal_ros.errors import UserError
    from selfcal_ros.loading import resolve_device

    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device("cpu").type == "cpu"
    if not torch.cuda.is_available():
        with pytest.raises(UserError, match="no CUDA device"):
            resolve_device("cuda")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine (CI has none)")
def test_the_learned_path_steps_on_cuda():
    """The worker's device: a default calibrator on cuda takes its learned steps there (nets and K on the GPU)."""
    from selfcal_ros.data.synthetic import generate
    from selfcal_ros.loading import calibrator_from_params
    from selfcal_ros.params import defaults

    seq = generate("turns", 16, 4, 640, 192, nominal_error=0.15)
    K = seq.K_nominal
    cal = calibrator_from_params({**defaults(), "device": "cuda"},
                                 PinholeCamera(640, 192, K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    for i, image in enumerate(seq.images):
        cal.add_frame(0.1 * i, image)
    for _ in range(2):
        cal.run_round()
    assert cal.net_steps > 0
    assert cal.intrinsics.raw["fx"].device.type == "cuda"
    assert next(cal.decoder.parameters()).device.type == "cuda"

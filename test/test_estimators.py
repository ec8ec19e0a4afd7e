"""The three estimators behind one protocol (core/calib/estimators/): on the same frames each proposes a K through
`run_round`, and each one's `held_out_cost` (the gate's A/B) scores the true K below a 10 % wrong one."""
from __future__ import annotations

import pytest
import torch

from selfcal_ros.core.calib.estimators import Estimator, NoProposal, Proposal, RoundInput
from selfcal_ros.core.calibrator import CalibratorConfig, OnlineCalibrator
from selfcal_ros.core.cameras.models import PARAM_NAMES
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.model import ModelConfig, SelfCalModel

torch.set_num_threads(1)
W, H = 320, 96


@pytest.fixture(scope="module")
def seq():
    from selfcal_ros.data.synthetic import generate

    return generate("turns", frames=24, seed=3, width=W, height=H, nominal_error=0.1)


def _calibrator(seq, name: str) -> OnlineCalibrator:
    """A calibrator with estimator `name` fed the whole sequence: known depth, and the poses only where the
    estimator takes them as given (photometric)."""
    cfg = CalibratorConfig(net_width=0, net_height=0, estimator=name, learn_online=False,
                           min_principal_point_fov_deg=0.0)
    cal = OnlineCalibrator(SelfCalModel(ModelConfig(width=160, height=64)), PinholeCamera.from_K(seq.K_nominal, W, H),
                           cfg)
    for i in range(len(seq.images)):
        cal.add_frame(float(seq.stamps[i]), seq.images[i], depth=seq.depth[i],
                      T_world_cam=seq.poses[i] if name == "photometric" else None)
    return cal


@pytest.mark.parametrize("name", ["window", "bundle", "photometric"])
def test_each_estimator_proposes_and_its_ab_prefers_the_truth(seq, name):
    torch.manual_seed(0)
    cal = _calibrator(seq, name)
    cfg = cal.config
    assert cal.ready() and cal.estimator == name
    method: Estimator = cal.method
    with cal._lock:
        inp = RoundInput(cal.buffer.train(), cal.buffer.held_out(cfg.holdout_triplets), 0.0, cal.published,
                         cal.nominal, (W, H), PARAM_NAMES)
    prop = method.run_round(inp)
    assert isinstance(prop, Proposal), prop.reason if isinstance(prop, NoProposal) else prop
    assert (prop.candidate.width, prop.candidate.height) == (W, H) and prop.steps > 0
    truth = PinholeCamera.from_K(seq.K, W, H)
    wrong = truth.with_values({"fx": 1.1 * truth.fx, "fy": 1.1 * truth.fy})
    good, bad = method.held_out_cost(truth), method.held_out_cost(wrong)
    assert good < bad, (name, good, bad)
    # the calibrator's own round goes through the same estimator and the gate, and names why it decided
    est = cal.run_round()
    assert est.reason and est.decision.code is not None


def test_the_window_ab_is_not_decided_by_a_few_wild_observations(seq):
    """The held-out cost counts an observation beyond outlier_px like one behind the camera (a bounded cost): a
    few wild tracks on a held-out keyframe (a mover, a reflection, a track that jumped) must not outweigh the
    other keyframes' evidence. Before, the linear Huber tail let one 1000 px observation add 1000 / n to the mean:
    on real KITTI pixels through a turn the costs jumped 0.6 -> 10 -> 51 between rounds."""
    cal = _calibrator(seq, "window")
    cal.run_round()
    window = cal.method.window
    truth = PinholeCamera.from_K(seq.K, W, H)
    wrong = truth.with_values({"fx": 1.1 * truth.fx, "fy": 1.1 * truth.fy})
    good, bad = window.held_out_cost(truth), window.held_out_cost(wrong)
    assert good < bad, (good, bad)
    held = [f for f in window.tracker.frames if window.is_held(f.kf)]
    assert held
    for f in held:                         # 3 tracks of each held-out keyframe jump 1000 px
        f.pts[:3] += 1000.0
    wild_good, wild_bad = window.held_out_cost(truth), window.held_out_cost(wrong)
    # the ranking stands, and the wild tracks add at most their capped cost (3.5 each; before: +44 on the mean)
    assert wild_good < wild_bad, (good, bad, wild_good, wild_bad)
    assert wild_good - good < 1.0, (good, wild_good)

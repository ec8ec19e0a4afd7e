"""OnlineCalibrator mechanics with known depth and poses (so only K is learned, photometric estimator): it
converges, the gate accepts, bad input is handled, reset / set_reference work. The bundle estimator is covered by
test_bundle.py, the learned-depth path by test_replay.py."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from selfcal_ros.core.calibrator import CalibratorConfig, OnlineCalibrator
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.gate import GateConfig
from selfcal_ros.core.model import ModelConfig, SelfCalModel

torch.set_num_threads(1)  # OpenMP spin-waits make 2 threads far slower on a busy 2-core machine
W, H = 320, 96


@pytest.fixture(scope="module")
def seq():
    from selfcal_ros.data.synthetic import generate

    return generate("turns", frames=28, seed=0, width=W, height=H, nominal_error=0.15)


def make(seq, **kw) -> OnlineCalibrator:
    torch.manual_seed(0)
    model = SelfCalModel(ModelConfig(width=160, height=64))   # random nets: depth and pose come from the oracle
    # The photometric estimator uses known poses as given (the bundle estimator, tested in test_bundle.py, frees
    # them). Known poses pin cy, so the narrow-field-of-view hold (for free poses) is off unless a test sets it.
    kw.setdefault("estimator", "photometric")
    kw.setdefault("min_principal_point_fov_deg", 0.0)
    cfg = CalibratorConfig(net_width=0, net_height=0, steps_per_round=12, triplets_per_step=4,
                           aspect_tie=False, gate=GateConfig(aspect_tie=False), **kw)
    return OnlineCalibrator(model, PinholeCamera.from_K(seq.K_nominal, W, H), cfg)


def feed(cal: OnlineCalibrator, seq, rounds_every: int = 1, extra_rounds: int = 6):
    ests = []
    for i in range(len(seq.images)):
        kept = cal.add_frame(float(seq.stamps[i]), seq.images[i], depth=seq.depth[i], T_world_cam=seq.poses[i])
        if kept and cal.ready() and cal.keyframes_since_round >= rounds_every:
            ests.append(cal.run_round())
    for _ in range(extra_rounds):
        ests.append(cal.run_round())
    return ests


def test_converges_and_gate_accepts_with_known_depth_and_pose(seq):
    cal = make(seq)
    ests = feed(cal, seq)
    truth = PinholeCamera.from_K(seq.K, W, H)
    pub = cal.published
    assert any(e.accepted for e in ests), [e.reason for e in ests]
    assert all(e.reason for e in ests)
    assert (pub.width, pub.height) == (W, H)                   # K at the image size, not the net size
    assert abs(pub.fx - truth.fx) / truth.fx < 0.01
    assert abs(pub.fy - truth.fy) / truth.fy < 0.01
    assert abs(pub.cx - truth.cx) < 1.0 and abs(pub.cy - truth.cy) < 1.0
    e = ests[-1]
    assert e.excitation["yaw"] > 0.4 and all(e.observable.values())
    assert 0.0 <= e.confidence <= 1.0
    # the accepted estimates lowered the held-out loss
    acc = [x for x in ests if x.accepted]
    assert all(x.loss_candidate < x.loss_published for x in acc)

    cal.reset()
    assert cal.published == PinholeCamera.from_K(seq.K_nominal, W, H)
    ref = PinholeCamera(W * 2, H * 2, 700.0, 700.0, 300.0, 90.0)
    cal.set_reference(ref)
    assert cal.published == ref.scaled(W, H)                   # any resolution in, the image's out


def test_deterministic_for_a_seed(seq):
    a, b = make(seq), make(seq)
    for cal in (a, b):
        for i in range(10):
            cal.add_frame(float(seq.stamps[i]), seq.images[i], depth=seq.depth[i], T_world_cam=seq.poses[i])
    ea, eb = a.run_round(), b.run_round()
    assert ea.raw == eb.raw and ea.loss == eb.loss


def test_bad_input_is_reported_and_survived(seq):
    cal = make(seq)
    for i in range(8):
        cal.add_frame(float(seq.stamps[i]), seq.images[i])
    assert len(cal.buffer) > 0
    # timestamps going backwards: buffer reset, one clear note
    cal.add_frame(0.0, seq.images[9])
    notes = cal.pop_events()
    assert len(notes) == 1 and "backwards" in notes[0] and len(cal.buffer) == 0
    # another image size mid-stream: K rescaled to it, buffer reset
    before = cal.published
    small = np.ascontiguousarray(seq.images[10][::2, ::2])
    cal.add_frame(100.0, small)
    notes = cal.pop_events()
    assert len(notes) == 1 and "size changed" in notes[0]
    assert (cal.published.width, cal.published.height) == (W // 2, H // 2)
    assert cal.published.fx == pytest.approx(before.fx / 2)
    # the same frame twice and a stationary camera make no keyframes
    assert not cal.add_frame(100.0, small)
    assert not cal.add_frame(100.1, small)
    with pytest.raises(Exception, match="uint8 RGB"):
        cal.add_frame(101.0, small[..., 0])


def test_camera_bump_reconverges():
    """The camera is knocked mid-run (its focal length truly changes by -8 %): the estimate follows the new K
    within a bounded number of keyframes, because the FIFO buffer only holds `buffer_size` triplets."""
    from selfcal_ros.data.synthetic import default_K, generate

    K1 = default_K(W, H)
    before = generate("turns", frames=16, seed=0, width=W, height=H)
    after = generate("turns", frames=34, seed=1, width=W, height=H, fx=K1[0, 0] * 0.92, fy=K1[1, 1] * 0.92)
    cal = make(before, buffer_size=10)
    assert cal.published == PinholeCamera.from_K(K1, W, H)      # the nominal is right until the bump
    t0 = float(before.stamps[-1]) + 0.1
    kf_after, first_close = 0, None
    for part, offset in ((before, 0.0), (after, t0)):
        for i in range(len(part.images)):
            kept = cal.add_frame(offset + float(part.stamps[i]), part.images[i], depth=part.depth[i],
                                 T_world_cam=part.poses[i])
            kf_after += int(kept and part is after)
            if kept and cal.ready():
                cal.run_round()
                if part is after and first_close is None and abs(cal.published.fx / (K1[0, 0] * 0.92) - 1) < 0.02:
                    first_close = kf_after
    assert first_close is not None, f"never re-converged: published fx {cal.published.fx:.2f}, new {K1[0, 0] * 0.92:.2f}"
    assert first_close <= 30                                    # bounded: the buffer (10) plus the gate's rounds
    assert abs(cal.published.fx / (K1[0, 0] * 0.92) - 1) < 0.02

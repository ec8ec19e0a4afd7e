"""Bad input to the default (window) estimator, through the calibrator: a window whose tracks all sit on one moving
truck, black and frozen frames, a sudden camera bump, and a cut where every track dies. Each round ends in a
decision with a reason, no exception escapes, and nothing published is worse than the nominal.

The nets are random on purpose: the window estimator is depth-free (the learned depth only sets the window's metric
scale), so these cases test the geometry and the gate, not a depth net."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from selfcal_ros.core.calibrator import CalibratorConfig, Estimate, OnlineCalibrator
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.gate import HoldReason
from selfcal_ros.core.model import ModelConfig, SelfCalModel
from selfcal_ros.data.synthetic import generate

torch.set_num_threads(1)
W, H = 640, 192


@pytest.fixture(scope="module")
def turns():
    return generate("turns", 48, 0, W, H, nominal_error=0.15)


def _calibrator(nominal: PinholeCamera) -> OnlineCalibrator:
    torch.manual_seed(0)
    model = SelfCalModel(ModelConfig(width=320, height=96))
    # the learned path off: with random nets it would only cost time (test_learned.py tests it)
    cal = OnlineCalibrator(model, nominal, CalibratorConfig(net_width=0, net_height=0, learn_online=False))
    assert cal.estimator == "window"                     # the pinhole default
    return cal


def _feed(cal: OnlineCalibrator, frames: list[np.ndarray], dt: float = 0.1) -> list[Estimate]:
    out = []
    for i, img in enumerate(frames):
        if cal.add_frame(dt * i, img) and cal.ready() and cal.keyframes_since_round >= 2:
            out.append(cal.run_round())
    return out


def _never_worse(cal: OnlineCalibrator, truth: PinholeCamera, nominal: PinholeCamera, ests: list[Estimate]) -> None:
    assert ests and all(e.reason for e in ests)
    for cam in [e.published for e in ests] + [cal.published]:
        for n in ("fx", "fy"):
            err, err0 = abs(getattr(cam, n) / getattr(truth, n) - 1), abs(getattr(nominal, n) / getattr(truth, n) - 1)
            assert err <= err0 + 5e-4, (n, cam)
        for n in ("cx", "cy"):
            assert abs(getattr(cam, n) - getattr(truth, n)) <= abs(getattr(nominal, n) - getattr(truth, n)) + 0.05


def test_tracks_all_on_one_moving_truck_hold(turns):
    """No static texture at all: the only corners are on a truck's back that drifts right and grows (it closes in).
    One rigid plane does not observe K: every round holds, nothing moves."""
    rng = np.random.default_rng(3)
    back = cv2.GaussianBlur(rng.integers(0, 255, (120, 180, 3)).astype(np.uint8), (5, 5), 1.2)
    nominal = PinholeCamera.from_K(turns.K_nominal, W, H)
    frames = []
    for i in range(36):
        img = np.full((H, W, 3), 110, np.uint8)
        s = 1.0 + 0.015 * i
        patch = cv2.resize(back, (int(180 * s), int(120 * s)))
        x0, y0 = 150 + 4 * i, 40
        h, w = min(patch.shape[0], H - y0), min(patch.shape[1], W - x0)
        img[y0:y0 + h, x0:x0 + w] = patch[:h, :w]
        frames.append(img)
    cal = _calibrator(nominal)
    ests = _feed(cal, frames)
    assert len(ests) >= 5
    assert not any(e.accepted for e in ests), [e.reason for e in ests if e.accepted]
    assert cal.published == nominal


def test_black_and_frozen_frames_are_skipped_and_held(turns):
    """A black frame is skipped with an event; five copies of one frame (a frozen driver) make no keyframes; the
    rest of the turn still calibrates without ever publishing worse than the nominal."""
    frames = list(turns.images[:20]) + [np.zeros_like(turns.images[0])] + [turns.images[20]] * 5 \
        + list(turns.images[21:])
    nominal = PinholeCamera.from_K(turns.K_nominal, W, H)
    cal = _calibrator(nominal)
    ests = _feed(cal, frames)
    events = cal.pop_events()
    assert any("skipped" in e for e in events), events
    assert cal.keyframes <= len(turns.images)            # the frozen copies made no keyframes
    _never_worse(cal, PinholeCamera.from_K(turns.K, W, H), nominal, ests)


def test_a_sudden_camera_bump_keeps_what_is_published(turns):
    """From frame 24 on the image is shifted by (30, 12) px (the mount knocked by about 2.5 deg): the tracks follow
    or restart, and no decision publishes anything worse than the nominal."""
    M = np.float32([[1, 0, 30], [0, 1, 12]])
    frames = [img if i < 24 else cv2.warpAffine(img, M, (W, H), borderMode=cv2.BORDER_REFLECT)
              for i, img in enumerate(turns.images)]
    nominal = PinholeCamera.from_K(turns.K_nominal, W, H)
    cal = _calibrator(nominal)
    ests = _feed(cal, frames)
    _never_worse(cal, PinholeCamera.from_K(turns.K, W, H), nominal, ests)


def test_a_cut_where_every_track_dies_restarts_the_window_with_a_reason(turns):
    """Frame 16 cuts to another street (seed 5): no track survives. The window restarts there, the next round
    holds and says why, and the calibrator goes on with the new scene."""
    other = generate("turns", 24, 5, W, H)
    frames = list(turns.images[:16]) + list(other.images)
    nominal = PinholeCamera.from_K(turns.K_nominal, W, H)
    cal = _calibrator(nominal)
    ests = _feed(cal, frames)
    assert cal.window.tracker.lost_all >= 1
    restarted = [e for e in ests if "window restarted" in e.reason]
    assert restarted and all(not e.accepted and e.decision.code == HoldReason.NO_EVIDENCE for e in restarted)
    assert ests[-1].stamp > restarted[0].stamp                 # later rounds ran on the new scene
    _never_worse(cal, PinholeCamera.from_K(turns.K, W, H), nominal, ests)


def test_keyframes_faster_than_rounds_keep_a_bounded_backlog(turns):
    """Keyframes arriving faster than rounds (the node at 30 Hz of 1242x375 from a reliable camera once held 7000
    and was killed at 23 GB): at most `window` wait, the newest; the next round tracks them and still solves."""
    from selfcal_ros.core.calib.window_estimator import Evidence, WindowEstimator
    from selfcal_ros.core.keyframes import Keyframe

    est = WindowEstimator(window=16)
    images = turns.images
    for i in range(3 * len(images)):                     # every frame three times over, no round in between
        im = images[i % len(images)]
        net = torch.from_numpy(cv2.resize(im, (320, 96))).permute(2, 0, 1).float() / 255
        est.push(Keyframe(i, 0.1 * i, net, grey=cv2.cvtColor(im, cv2.COLOR_RGB2GRAY)))
        assert len(est._pending) <= 16
    kept = [k.index for k in est._pending]
    assert kept == list(range(3 * len(images) - 16, 3 * len(images)))
    K = turns.K_nominal
    out = est.run_round(PinholeCamera(W, H, K[0, 0], K[1, 1], K[0, 2], K[1, 2]),
                        lambda x: torch.full((len(x), 1, x.shape[2], x.shape[3]), 15.0))
    assert not est._pending and len(est.tracker.frames) == 16
    assert isinstance(out, Evidence), out

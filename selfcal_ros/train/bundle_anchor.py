"""K anchored to the window bundle adjustment during training (`selfcal train --bundle-every N`).

Why: in self-supervised training the pose net and K co-adapt along a valley where a focal error trades against
rotation (measured: the bundled model's own K came out 7.3 % short; fine-tuning from a 15 % wrong K with the
depth net frozen and the pose net free moved fx only from 15 % to 13.5 % in 40 steps). Every N steps this runs
the online calibrator's geometric back-end (core/calib/: corner tracks kept across the frames of the longest
training clip, a GTSAM bundle adjustment with one shared calibration, the depth net only for the metric scale)
from the model's current K, and sets each parameter the window observes (its rotation and marginal sigma, the
same rules as online). Between anchors the photometric gradient moves K as before, and the pose net learns the
anchored K's geometry.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import torch

from selfcal_ros.core.calib.window_estimator import NoEvidence, WindowEstimator
from selfcal_ros.core.cameras.models import PARAM_NAMES
from selfcal_ros.core.keyframes import Keyframe
from selfcal_ros.data.datasets import TripletDataset, to_tensor

TRACK_MAX_WIDTH = 1280       # as the node: corners tracked at the recorded size, at most this wide


@dataclass(frozen=True)
class Anchor:
    camera: Any                 # the window's camera at the training size
    std: dict[str, float]       # 1-sigma per parameter, training-size pixels
    keyframes: int
    applied: tuple[str, ...]    # the parameters set (those the window observed)
    why: str = ""               # why nothing was set, when nothing was


@torch.no_grad()
def bundle_anchor(model: Any, dataset: TripletDataset, max_keyframes: int = 64, rounds: int = 3,
                  max_std: float = 0.05) -> Anchor | None:
    """Solve the window over up to `max_keyframes` consecutive frames of the longest clip from the model's K
    (`rounds` solves: the first holds every parameter until the window's rotation is known) and set the observed
    parameters; None when the clip has fewer than 3 frames.

    max_std: the largest (inflated) 1-sigma of the focal, relative, that may set it. Looser than the node's 1 %:
    an anchor is taken again every N steps and the IntrinsicNet learns in between, and at training sizes the
    tracks are coarse (measured: 30 frames of turns at 320x96, fx +4.4 % from +15 % at a 4.6 % sigma)."""
    clip = max(dataset.clips, key=lambda c: len(c.centers))
    if not clip.centers:
        return None
    first, last = min(clip.centers) - 1, max(clip.centers) + 1
    frames = list(range(first, min(last, first + max_keyframes - 1) + 1))
    if len(frames) < 3:
        return None
    w, h = dataset.width, dataset.height
    nw, nh = clip.native_size or (w, h)
    tw, th = (nw, nh) if nw <= TRACK_MAX_WIDTH else (TRACK_MAX_WIDTH, round(nh * TRACK_MAX_WIDTH / nw))
    device = next(model.parameters()).device
    camera = model.camera()
    was_training = model.training
    model.eval()
    window = WindowEstimator(window=max_keyframes, aspect_tie=bool(model.config.aspect_tie), max_sigma_focal=max_std)
    for k, i in enumerate(frames):
        grey = cv2.cvtColor(clip.image(i, tw, th), cv2.COLOR_RGB2GRAY)
        window.push(Keyframe(k, 0.1 * k, to_tensor(clip.image(i, w, h)).to(device), grey=grey))
    start = camera.scaled(tw, th)
    ev: Any = NoEvidence("no round")
    for _ in range(rounds):
        ev = window.run_round(start, model.predict_depth, PARAM_NAMES)
        if isinstance(ev, NoEvidence):
            break
        start = ev.candidate
    model.train(was_training)
    if isinstance(ev, NoEvidence):
        return Anchor(camera, {}, len(frames), (), ev.reason)
    found = ev.candidate.scaled(w, h)
    scale = w / tw
    std = {n: v * scale for n, v in ev.sigma_px.items() if n in PARAM_NAMES}
    observed = tuple(n for n in PARAM_NAMES if ev.observed.get(n))
    if observed:
        values = {n: getattr(found if n in observed else camera, n) for n in PARAM_NAMES}
        model.intrinsics.set_camera(type(camera)(w, h, **values))
    why = "" if observed else "; ".join(f"{n}: {ev.why[n]}" for n in PARAM_NAMES if n in ev.why)
    return Anchor(found, std, len(frames), observed, why)

"""K anchored to a sparse bundle adjustment during training (`selfcal train --bundle-every N`).

Why: in self-supervised training the pose net and K co-adapt along a valley where a focal error trades against
rotation (measured: the bundled model's own K came out 7.3 % short; fine-tuning from a 15 % wrong K with the
depth net frozen and the pose net free moved fx only from 15 % to 13.5 % in 40 steps). Every N steps this takes
the training triplets' corners, tracked frame to frame, adjusts K, the poses and the corner depths (the depth
net's prediction as the prior; core/bundle.py, the online calibrator's estimator) and sets the IntrinsicNet to
the result when its 1-sigma is small enough. Between anchors the photometric gradient moves K as before, and the
pose net learns the anchored K's geometry.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch

from selfcal_ros.core.bundle import bundle_adjust, track_triplet
from selfcal_ros.core.gate import PARAM_NAMES
from selfcal_ros.data.datasets import TripletDataset, to_tensor


@dataclass(frozen=True)
class Anchor:
    camera: Any          # the adjusted camera at the training size
    std: dict[str, float]
    triplets: int
    applied: bool


@torch.no_grad()
def bundle_anchor(model: Any, dataset: TripletDataset, max_triplets: int = 48, iterations: int = 30,
                  max_std: float = 0.02) -> Anchor | None:
    """Adjust the model's current K over up to `max_triplets` evenly spread, unaugmented dataset triplets and set
    it when the focal length's 1-sigma is at most `max_std`; None when fewer than 2 triplets could be tracked."""
    items = dataset.items
    pick = np.unique(np.linspace(0, len(items) - 1, min(max_triplets, len(items))).round().astype(int))
    w, h = dataset.width, dataset.height
    camera = model.camera()
    device = next(model.parameters()).device
    tracks = []
    was_training = model.training
    model.eval()
    for i in pick:
        c, t = items[i]
        rgb = [dataset.clips[c].image(j, w, h) for j in (t - 1, t, t + 1)]
        depth = model.predict_depth(to_tensor(rgb[1])[None].to(device))[0, 0].float().cpu().numpy()
        tr = track_triplet(tuple(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in rgb), depth, camera)
        if tr is not None:
            tracks.append(tr)
    model.train(was_training)
    if len(tracks) < 2:
        return None
    fit = bundle_adjust(tracks, camera, PARAM_NAMES, bool(model.config.aspect_tie), iterations)
    rel = fit.std_relative_to_fx()
    focal_std = max(rel.get("fx", np.inf), rel.get("fy", np.inf))
    applied = bool(focal_std <= max_std)
    if applied:
        model.intrinsics.set_camera(fit.camera)
    return Anchor(fit.camera, fit.std, len(tracks), applied)

"""Run a depth predictor over frames with ground truth; compare a learned K with the true one."""
from __future__ import annotations

from collections import defaultdict
from typing import Callable

import numpy as np
import torch
from torch.utils.data import DataLoader

from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.data.clips import Clip
from selfcal_ros.data.datasets import EvalFrames
from selfcal_ros.evaluate.metrics import DepthMetricAccumulator, intrinsics_error

DepthFn = Callable[[torch.Tensor], torch.Tensor]  # img (B, 3, H, W) in [0, 1] -> depth (B, 1, H, W)


def group_of(clip: Clip) -> str:
    """Rows of the report: synthetic clips group by motion ('synthetic-turns-3' -> 'turns'), others by name."""
    parts = clip.name.split("-")
    return parts[1] if parts[0] == "synthetic" and len(parts) == 3 else clip.name


def evaluate_depth(depth_fn: DepthFn, clips: list[Clip], width: int, height: int, crop: str = "garg",
                   median_scaling: bool = True, batch: int = 4) -> dict[str, dict]:
    """Eigen metrics per group and over all frames -> {"all": {...}, group: {...}} (clips without GT skipped)."""
    clips = [c for c in clips if c.centers and c.depth(c.centers[0]) is not None]
    if not clips:
        return {}
    frames = EvalFrames(clips, width, height)
    # GT maps can differ in size between clips (KITTI dates): one image per batch then.
    sizes = {tuple(np.shape(c.depth(c.centers[0]))) for c in clips}
    loader = DataLoader(frames, batch_size=batch if len(sizes) == 1 else 1, shuffle=False)
    acc: dict[str, DepthMetricAccumulator] = defaultdict(lambda: DepthMetricAccumulator(crop, median_scaling))
    with torch.no_grad():
        for item in loader:
            pred = depth_fn(item["image"])
            pred = pred.detach().cpu().numpy() if isinstance(pred, torch.Tensor) else np.asarray(pred)
            for k in range(pred.shape[0]):
                gt = item["depth"][k].numpy()
                group = group_of(clips[int(item["clip"][k])])
                acc["all"].add(pred[k, 0], gt)
                acc[group].add(pred[k, 0], gt)
    return {name: a.result() for name, a in acc.items()}


def evaluate_intrinsics(learned: PinholeCamera, truth: PinholeCamera | None) -> dict | None:
    """Learned vs true K at the truth's resolution (the model's K is rescaled) -> learned, truth, error."""
    if truth is None:
        return None
    est = learned.scaled(truth.width, truth.height)
    return {"width": truth.width, "height": truth.height, "learned": est.as_dict(), "truth": truth.as_dict(),
            "error": intrinsics_error(est.as_dict(), truth.as_dict())}

"""Triplet datasets over clips: what the training loop and the evaluator iterate."""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch
from torch.utils.data import Dataset

from selfcal_ros.core.cameras.models import PARAM_NAMES
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.data.clips import Clip

# frames (T, 3, H, W) in [0, 1], a seeded Generator -> augmented frames (e.g. selfcal_ros.train.augment.Augment)
AugmentFn = Callable[[torch.Tensor, np.random.Generator], torch.Tensor]


def to_tensor(img: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 -> (3, H, W) float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float().div_(255.0)


class TripletDataset(Dataset):
    """Item i -> {"frames": (3, 3, H, W) float32 [prev, cur, next], "index": i (, "depth": (1, H, W))}, at the
    network size.

    Augmentation draws from a Generator seeded by (seed, epoch, i), so the sample is a pure function of those:
    resuming mid-epoch, or using any number of loader workers, gives the bytes an uninterrupted run sees.
    """

    def __init__(self, clips: list[Clip], width: int, height: int, augment: AugmentFn | None = None, seed: int = 0,
                 with_depth: bool = False, with_pose: bool = False):
        self.clips = clips
        self.with_pose = with_pose  # also return the true T_src_tgt of both sources, "pose": (2, 4, 4) [prev, next]
        self.with_depth = with_depth  # also return the target's true depth (1, H, W): needs clips at network size
        self.width, self.height = width, height
        self.augment = augment
        self.seed = seed
        self.epoch = 0
        self.items = [(c, t) for c, clip in enumerate(clips) for t in clip.centers]

    def __len__(self) -> int:
        return len(self.items)

    def set_epoch(self, epoch: int) -> None:
        """Call before each epoch's loader iterator is made (non-persistent workers copy the dataset then)."""
        self.epoch = epoch

    def __getitem__(self, i: int) -> dict:
        c, t = self.items[i]
        clip = self.clips[c]
        frames = torch.stack([to_tensor(clip.image(j, self.width, self.height)) for j in (t - 1, t, t + 1)])
        if self.augment is not None:
            frames = self.augment(frames, np.random.default_rng([self.seed, self.epoch, i]))
        item = {"frames": frames, "index": i}
        if self.with_depth:      # zeros for a clip without depth (a real one among synthetic): the loss skips it
            d = clip.depth(t)
            item["depth"] = (torch.zeros(1, self.height, self.width) if d is None
                             else torch.from_numpy(np.asarray(d, dtype=np.float32))[None])
        if self.with_pose:
            item["pose"] = torch.from_numpy(np.stack([clip.relative_pose(t - 1, t),
                                                      clip.relative_pose(t + 1, t)]).astype(np.float32))
        return item

    def nominal_camera(self) -> PinholeCamera | None:
        """The clips' claimed K at the network size (the median over clips: KITTI dates differ slightly)."""
        cams = [c.camera.scaled(self.width, self.height) for c in self.clips if c.camera is not None]
        if not cams:
            return None
        if cams[0].model_name != "pinhole":     # a fisheye (FisheyeCamera): every native parameter
            first = cams[0]
            med = {k: float(np.median([c.as_dict()[k] for c in cams])) for k in first.as_dict()}
            return type(first).from_dict(first.model, self.width, self.height, med, first.fov_deg)
        med = {k: float(np.median([getattr(c, k) for c in cams])) for k in PARAM_NAMES}
        return PinholeCamera(self.width, self.height, **med)

    def true_camera(self) -> PinholeCamera | None:
        """The true K at the network size when every clip knows it and they agree (synthetic data), else None."""
        cams = [c.truth.scaled(self.width, self.height) for c in self.clips if c.truth is not None]
        if not cams or len(cams) != len(self.clips):
            return None
        first = cams[0]
        same = all(np.allclose(c.K, first.K, rtol=1e-6, atol=1e-6) for c in cams)
        return first if same else None


class EvalFrames(Dataset):
    """Target frames with ground-truth depth: item -> {"image": (3, H, W) at network size,
    "depth": (H0, W0) float32 GT at native size, "clip": int, "t": int}."""

    def __init__(self, clips: list[Clip], width: int, height: int):
        self.clips, self.width, self.height = clips, width, height
        self.items = [(c, t) for c, clip in enumerate(clips) for t in clip.centers]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        c, t = self.items[i]
        clip = self.clips[c]
        gt = clip.depth(t)
        return {"image": to_tensor(clip.image(t, self.width, self.height)),
                "depth": torch.from_numpy(np.asarray(gt, dtype=np.float32)), "clip": c, "t": t}

"""The networks a calibrator fine-tunes online, and what the triplet estimators and the learned path compute with
them: frozen depth and pose-encoder caches per triplet, the triplets' motion (pose decoder, PnP, or free per-triplet
poses), the IntrinsicNet's K, and a snapshot to roll a diverged round back to.

What is learned and what is frozen (why: CPU budget, docs/DESIGN.md): the depth net and the pose encoder are frozen
(depth and features computed once per triplet); the pose *decoder* and the IntrinsicNet take Adam steps.
"""
from __future__ import annotations

import copy
from typing import Any, Callable

import cv2
import numpy as np
import torch

from selfcal_ros.core.calib.config import CalibratorConfig
from selfcal_ros.core.calib.types import Camera, DepthFn
from selfcal_ros.core.calib.view_loss import identity_loss, photometric_loss
from selfcal_ros.core.cameras.models import CameraModel, PARAM_NAMES
from selfcal_ros.core.cameras.registry import camera_from_values
from selfcal_ros.core.geometry import matrix_to_axis_angle, pose_from_axisangle_translation
from selfcal_ros.core.keyframes import Triplet
from selfcal_ros.core.networks import IntrinsicNet
from selfcal_ros.core.pose_init import pnp_pose

LensMask = Callable[[], torch.Tensor | None]     # -> (1, 1, h, w) bool image circle at the net size, None for pinhole


class TripletNets:
    """model: a SelfCalModel (its depth and pose nets; its own IntrinsicNet is not used: K starts from `reset`).
    published() -> the published K (free per-triplet poses start from PnP at it). Not thread-safe: the worker's."""

    def __init__(self, model: torch.nn.Module, config: CalibratorConfig, device: torch.device,
                 camera_model: CameraModel, depth_fn: DepthFn | None, lens_mask: LensMask,
                 published: Callable[[], Camera]) -> None:
        self.config = config
        self.device = device
        self.model = model.to(device).eval()  # eval: BatchNorm keeps its statistics on tiny batches
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.depth_fn = depth_fn
        self.camera_model = camera_model
        self.fisheye = config.camera_model != "pinhole"
        self.lens_mask = lens_mask
        self._published = published
        self._decoder0 = copy.deepcopy(model.pose_net.decoder.state_dict())
        self.decoder = model.pose_net.decoder
        self.intrinsics: IntrinsicNet
        self.optimizer: torch.optim.Optimizer
        self.rng: np.random.Generator

    def reset(self, start: Camera, held_axes: tuple[str, ...]) -> None:
        """Fresh IntrinsicNet at `start` (held_axes frozen), pose decoder back to the checkpoint, new optimiser
        and RNG."""
        cfg = self.config
        self.model.pose_net.decoder.load_state_dict(self._decoder0)
        self.decoder = self.model.pose_net.decoder
        for p in self.decoder.parameters():
            p.requires_grad_(True)
        self.intrinsics = IntrinsicNet(cfg.net_width, cfg.net_height, cfg.camera_model,
                                       start.without_lens,
                                       aspect_tie=cfg.aspect_tie).to(self.device)
        if held_axes:
            self.intrinsics.set_frozen(held_axes)
        shape = [self.intrinsics.raw[n] for n in self.intrinsics.names[len(PARAM_NAMES):]]
        self.optimizer = torch.optim.Adam([
            {"params": [p for p in self.intrinsics.trainable_parameters() if all(p is not q for q in shape)],
             "lr": cfg.lr_intrinsics},
            {"params": list(self.decoder.parameters()), "lr": cfg.lr_pose}]
            + ([{"params": shape, "lr": cfg.lr_intrinsics * cfg.lr_shape_scale}] if shape else []))
        self.rng = np.random.default_rng(cfg.seed)

    def set_rates(self, config: CalibratorConfig) -> None:
        """New learning rates (set_option) without losing the optimiser's state."""
        self.config = config
        self.optimizer.param_groups[0]["lr"] = config.lr_intrinsics
        self.optimizer.param_groups[1]["lr"] = config.lr_pose
        if len(self.optimizer.param_groups) > 2:    # a fisheye's shape parameters
            self.optimizer.param_groups[2]["lr"] = config.lr_intrinsics * config.lr_shape_scale

    def predict_depth(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, h, w) [0, 1] -> (B, 1, h, w): the depth backend (depth_fn, else the depth net)."""
        return self.depth_fn(images) if self.depth_fn is not None else self.model.predict_depth(images)

    def sample(self, triplets: list[Triplet]) -> list[Triplet]:
        """A training batch: triplets_per_step drawn from `triplets` (with replacement when there are fewer)."""
        n = self.config.triplets_per_step
        idx = self.rng.choice(len(triplets), size=n, replace=len(triplets) < n)
        return [triplets[i] for i in idx]

    # -- per-triplet caches (computed once) -----------------------------------------------------------------
    @torch.no_grad()
    def fill_caches(self, triplets: list[Triplet]) -> None:
        """Frozen target depth, identity loss and known relative poses, once per triplet (pose-encoder features:
        pose_features, only where the pose net is used)."""
        todo = [t for t in triplets if t.depth is None]
        if not todo:
            return
        cur = torch.stack([t.frames[1].image for t in todo])
        known = [t.frames[1].depth for t in todo]
        if any(k is None for k in known):
            depth = self.predict_depth(cur)
        ident = identity_loss(torch.stack([torch.stack([f.image for f in t.frames]) for t in todo]))
        for i, t in enumerate(todo):
            t.depth = known[i] if known[i] is not None else depth[i]
            t.cache["identity"] = ident[i]
        for t in todo:
            poses = [f.pose for f in t.frames]
            if all(p is not None for p in poses):
                # T_src_cur = inv(T_world_src) @ T_world_cur
                t.cache["T"] = tuple(torch.from_numpy(np.linalg.inv(poses[j]) @ poses[1]).float().to(self.device)
                                     for j in (0, 2))

    @torch.no_grad()
    def pose_features(self, triplets: list[Triplet]) -> None:
        """Frozen pose-encoder features of both pairs, once per triplet (the bundle estimator never needs them)."""
        todo = [t for t in triplets if "feat" not in t.cache]
        if not todo:
            return
        # Pose encoder on the temporally ordered pairs (prev, cur) and (cur, next); the decoder reads the last map.
        pairs = torch.cat([torch.stack([torch.cat([t.frames[0].image, t.frames[1].image]) for t in todo]),
                           torch.stack([torch.cat([t.frames[1].image, t.frames[2].image]) for t in todo])])
        feats = self.model.pose_net.encoder(pairs)[-1]
        n = len(todo)
        for i, t in enumerate(todo):
            t.cache["feat"] = (feats[i], feats[n + i])

    @staticmethod
    def stack(batch: list[Triplet]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> frames (B, 3, 3, h, w), depth (B, 1, h, w), identity loss (B, 2, h, w)."""
        frames = torch.stack([torch.stack([f.image for f in t.frames]) for t in batch])
        return (frames, torch.stack([t.depth for t in batch]),
                torch.stack([t.cache["identity"] for t in batch]))

    # -- motion ----------------------------------------------------------------------------------------------
    def net_motion(self, batch: list[Triplet]) -> tuple[torch.Tensor, torch.Tensor]:
        """-> axis-angle (2B, 3) and translation (2B, 3) from the pose decoder: rows [:B] (prev, cur), [B:] (cur, next)."""
        self.pose_features(batch)
        f0 = torch.stack([t.cache["feat"][0] for t in batch])
        f1 = torch.stack([t.cache["feat"][1] for t in batch])
        aa, tr = self.decoder([torch.cat([f0, f1])])
        return aa[:, 0], tr[:, 0]

    def initial_motion(self, batch: list[Triplet], camera: Camera) -> torch.Tensor:
        """(B, 2, 6) rows [T_cur_prev, T_next_cur] as (axis-angle, translation): PnP at `camera` (net size) where
        it succeeds (see pose_init: the pose net's guess is a poor start), else the pose net."""
        with torch.no_grad():
            m = motion_rows(*self.net_motion(batch))
        cam_net, lens = camera.scaled(self.config.net_width, self.config.net_height), self.lens_numpy()

        def solve(grey_tgt: np.ndarray, grey_src: np.ndarray, depth: np.ndarray):
            return pnp_pose(grey_tgt, grey_src, depth, cam_net, lens)
        for i, t in enumerate(batch):
            geo = _pnp_motion(t, solve)
            if geo is not None:
                m[i] = geo.to(m)
        return m

    def refined_motion(self, batch: list[Triplet]) -> torch.Tensor:
        """(B, 2, 6) free motion parameters of each triplet (test-time pose refinement), created on first use.

        Why: the pose net's rotation error trades directly against fx (image shift ~ fx * yaw), so a biased net
        biases K; free per-triplet poses optimised jointly with the shared K leave K to the image evidence of many
        triplets. Each triplet carries (2, 6) parameters and a tiny Adam of its own (triplets come and go)."""
        new = [t for t in batch if "motion" not in t.cache]
        if new:
            for t, m in zip(new, self.initial_motion(new, self._published())):
                m = m.clone().requires_grad_(True)
                t.cache["motion"] = m
                t.cache["motion_opt"] = torch.optim.Adam([m], lr=self.config.lr_pose_refine)
        return torch.stack([t.cache["motion"] for t in batch])

    def poses(self, batch: list[Triplet], motion: torch.Tensor | None = None
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> T_prev_cur (B, 4, 4), T_next_cur (B, 4, 4), axis-angle of both pairs (B, 2, 3) in temporal order.

        motion (B, 2, 6): explicit motion rows; default the refined ones (pose_refine) or the pose net's."""
        if motion is None and self.config.pose_refine:
            motion = self.refined_motion(batch)
        if motion is None:
            aa, tr = self.net_motion(batch)
        else:
            aa = torch.cat([motion[:, 0, :3], motion[:, 1, :3]])
            tr = torch.cat([motion[:, 0, 3:], motion[:, 1, 3:]])
        n = len(batch)
        # Row 0 maps the earlier frame into the later one, (prev, cur) -> T_cur_prev: invert; row 1 is T_next_cur.
        T_prev = pose_from_axisangle_translation(aa[:n], tr[:n], invert=True)
        T_next = pose_from_axisangle_translation(aa[n:], tr[n:])
        fixed = [i for i, t in enumerate(batch) if "T" in t.cache]
        if fixed:
            T_prev, T_next = T_prev.clone(), T_next.clone()
            for i in fixed:
                T_prev[i], T_next[i] = batch[i].cache["T"]
        rot = torch.stack([aa[:n], aa[n:]], 1)
        for i in fixed:  # excitation from the known motion
            rot[i] = torch.stack([_rotvec(batch[i].cache["T"][0].inverse()), _rotvec(batch[i].cache["T"][1])])
        return T_prev, T_next, rot

    def net_poses(self, batch: list[Triplet]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The pose decoder's motion of each triplet -> T_prev_cur (B, 4, 4), T_next_cur (B, 4, 4) and the motion
        rows (B, 2, 6) [T_cur_prev, T_next_cur] as (axis-angle, translation)."""
        motion = motion_rows(*self.net_motion(batch))
        T_prev, T_next, _ = self.poses(batch, motion)
        return T_prev, T_next, motion

    # -- cameras at the net size -----------------------------------------------------------------------------
    def net_params(self, cam: Camera, n: int) -> torch.Tensor:
        """What photometric_loss takes for `cam` at the net size: its camera model's parameters (n, P)."""
        p = cam.scaled(self.config.net_width, self.config.net_height).tensor(torch.float32)
        return p.to(self.device).expand(n, -1)

    def learned(self, n: int) -> torch.Tensor:
        """The IntrinsicNet's current parameters as photometric_loss takes them (differentiable): (n, P)."""
        return self.intrinsics.values()[None].expand(n, -1)

    def lens_numpy(self) -> np.ndarray | None:
        """(h, w) bool image circle at the net size; None for pinhole."""
        lens = self.lens_mask()
        return None if lens is None else lens[0, 0].cpu().numpy()

    def loss(self, frames: torch.Tensor, depth: torch.Tensor, T_prev: torch.Tensor, T_next: torch.Tensor,
             params: torch.Tensor, identity: torch.Tensor | None = None, reduce: bool = True) -> torch.Tensor:
        """photometric_loss through this camera model, inside a fisheye's image circle (shapes: view_loss)."""
        return photometric_loss(frames, depth, T_prev, T_next, self.camera_model, params, identity, reduce,
                                self.lens_mask())

    def camera(self, values: dict[str, float], width: int, height: int) -> Camera:
        """A camera of the configured model from parameter values (a fisheye's shape kept inside its open domain)."""
        v = dict(values)
        for n in self.camera_model.shape_names:
            lo, hi = self.camera_model.shape_domain[n]
            v[n] = min(max(v[n], lo + 1e-6), hi - 1e-6)
        return camera_from_values(self.config.camera_model, width, height, v, self.intrinsics.fov_deg)

    # -- scores and rollback ---------------------------------------------------------------------------------
    def photometric_held_out(self, camera: Camera, held: list[Triplet]) -> float:
        """Photometric loss of `camera` (any size) on held-out triplets with the frozen depth. With pose_refine the
        poses are first fitted to *this* camera (a PnP start at its K, ab_pose_steps of photometric pose-only
        refinement), so that the A/B cannot favour the K the training poses were co-tuned with."""
        cfg = self.config
        frames, depth, ident = self.stack(held)
        K = self.net_params(camera, len(held))
        motion = None
        if cfg.pose_refine:
            motion = self.initial_motion(held, camera).requires_grad_(True)
            opt = torch.optim.Adam([motion], lr=cfg.lr_pose_refine)
            free = any("T" not in t.cache for t in held)     # known poses (sensor, ground truth) are not refitted
            for _ in range(cfg.ab_pose_steps if free else 0):
                T_prev, T_next, _ = self.poses(held, motion)
                loss = self.loss(frames, depth, T_prev, T_next, K, ident)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
        with torch.no_grad():
            T_prev, T_next, _ = self.poses(held, None if motion is None else motion.detach())
            return float(self.loss(frames, depth, T_prev, T_next, K, ident))

    def snapshot(self) -> dict[str, Any]:
        """The learning state a diverged round rolls back to (K, pose decoder, optimiser)."""
        return copy.deepcopy({"intrinsics": self.intrinsics.state_dict(), "decoder": self.decoder.state_dict(),
                              "optimizer": self.optimizer.state_dict()})

    def restore(self, snapshot: dict[str, Any], batch: list[Triplet]) -> None:
        """Back to `snapshot`; the batch's free poses are forgotten (they took the diverged steps)."""
        self.intrinsics.load_state_dict(snapshot["intrinsics"])
        self.decoder.load_state_dict(snapshot["decoder"])
        self.optimizer.load_state_dict(snapshot["optimizer"])
        for t in batch:
            t.cache.pop("motion", None)
            t.cache.pop("motion_opt", None)


def _pnp_motion(t: Triplet, solve: Callable[[np.ndarray, np.ndarray, np.ndarray], Any]) -> torch.Tensor | None:
    """(2, 6) motion rows [T_cur_prev, T_next_cur] as (axis-angle, translation) from PnP, or None.

    solve(grey_tgt, grey_src, depth_tgt) -> T_src_tgt as (rotation vector, translation), or None."""
    if "grey" not in t.cache:
        t.cache["grey"] = [(f.image.mean(0) * 255.0).round().byte().cpu().numpy() for f in t.frames]
    grey = t.cache["grey"]
    depth = t.depth[0].detach().cpu().numpy()
    prev = solve(grey[1], grey[0], depth)   # T_prev_cur
    nxt = solve(grey[1], grey[2], depth)    # T_next_cur
    if prev is None or nxt is None:
        return None
    R_prev = cv2.Rodrigues(prev[0])[0]
    row0 = np.concatenate([-prev[0], -R_prev.T @ prev[1]])  # inverse: T_cur_prev
    row1 = np.concatenate([nxt[0], nxt[1]])
    return torch.from_numpy(np.stack([row0, row1])).float()


def motion_rows(aa: torch.Tensor, tr: torch.Tensor) -> torch.Tensor:
    """The decoder's (2B, 3) axis-angle and translation, rows [:B] (prev, cur), [B:] (cur, next) -> (B, 2, 6)."""
    n = len(aa) // 2
    return torch.stack([torch.cat([aa[:n], tr[:n]], 1), torch.cat([aa[n:], tr[n:]], 1)], 1)


def _rotvec(T: torch.Tensor) -> torch.Tensor:
    """(4, 4) -> (3,) axis-angle of its rotation."""
    return matrix_to_axis_angle(T[None, :3, :3])[0]

"""The photometric estimator: `steps_per_round` Adam steps of the IntrinsicNet (and free per-triplet poses, with
pose_refine) on Monodepth2's loss over random training triplets; the round's estimate is the mean K of its second
half (Polyak average). Its A/B is photometric, on held-out triplets with their poses re-fitted to each K."""
from __future__ import annotations

import math

import numpy as np
import torch

from selfcal_ros.core.calib.estimators import NoProposal, Proposal, RoundInput
from selfcal_ros.core.calib.estimators.triplets import TripletEstimator
from selfcal_ros.core.calib.types import Camera
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.gate import HoldReason
from selfcal_ros.core.keyframes import Triplet


def diverged(nets, snapshot: dict, step: int, batch: list[Triplet]) -> NoProposal:
    """A non-finite loss or gradient: the nets back to `snapshot`, the batch's free poses forgotten, and the
    batch's triplets whose depth itself is not finite (a failing depth backend would diverge every round) to drop."""
    nets.restore(snapshot, batch)
    bad = tuple(t for t in batch if not bool(torch.isfinite(t.depth).all()))
    return NoProposal(f"diverged (non-finite loss or gradient at step {step + 1} of the round); learning state "
                      "rolled back", HoldReason.DIVERGED, event=True, discard=bad, steps=step)


class PhotometricEstimator(TripletEstimator):
    def run_round(self, inp: RoundInput) -> Proposal | NoProposal:
        nets, cfg = self.nets, self.nets.config
        nets.fill_caches(inp.train + inp.held)
        snapshot = nets.snapshot()
        losses, values, rots = [], [], []
        for step in range(cfg.steps_per_round):
            batch = nets.sample(inp.train)
            frames, depth, ident = nets.stack(batch)
            T_prev, T_next, rot = nets.poses(batch)
            K = nets.learned(len(batch))
            loss = nets.loss(frames, depth, T_prev, T_next, K, ident)
            if not torch.isfinite(loss):
                return diverged(nets, snapshot, step, batch)
            nets.optimizer.zero_grad(set_to_none=True)
            motion_opts = [t.cache["motion_opt"] for t in batch if "motion_opt" in t.cache] if cfg.pose_refine else []
            for o in motion_opts:
                o.zero_grad(set_to_none=True)
            loss.backward()
            if not all(bool(torch.isfinite(p.grad).all()) for p in nets.intrinsics.trainable_parameters()
                       if p.grad is not None):
                return diverged(nets, snapshot, step, batch)
            nets.optimizer.step()
            for o in dict.fromkeys(motion_opts):  # a triplet drawn twice in a batch steps once
                o.step()
            losses.append(float(loss.detach()))
            rots.append(rot.detach().abs().reshape(-1, 3).mean(0))
            if step >= cfg.steps_per_round // 2:
                values.append(nets.intrinsics.values().detach().double().cpu().numpy())
        raw = nets.camera(dict(zip(nets.camera_model.param_names, np.mean(values, axis=0).tolist())), cfg.net_width,
                          cfg.net_height)
        # axis-angle components: x = pitch (y down, z forward), y = yaw.
        rate = torch.stack(rots).mean(0) * 180.0 / math.pi
        return self.propose(raw, float(np.mean(losses)), {"yaw": float(rate[1]), "pitch": float(rate[0])}, None,
                            inp.train, inp.held, inp.size, cfg.steps_per_round)

    def held_out_loss(self, camera: Camera, held: list[Triplet]) -> float:
        self.nets.fill_caches(held)
        return self.nets.photometric_held_out(camera, held)

    def restart(self, start: Camera) -> None:
        super().restart(start)
        # The principal-point hold is for this estimator (free poses absorb a shift here); the bundle adjustments
        # learn cy from a 29 deg tall image (measured, 8 seeds: median |cy| error 0.9 px from 2.7 px).
        self.held_axes = () if self.nets.fisheye else narrow_axes(start, self.nets.config.min_principal_point_fov_deg)


def narrow_axes(cam: PinholeCamera, min_fov_deg: float) -> tuple[str, ...]:
    """Principal-point coordinates to hold: those whose axis spans less than `min_fov_deg` of field of view.

    Why: with free poses a principal-point shift is nearly a rotation; only the perspective (second-order) part of
    the flow tells them apart, and it grows with the squared field of view. On a KITTI-like 3.3:1 image (~81 deg
    across, ~29 deg high) cy drifted from a 2.7 px error to +4..+7 px on synthetic turns while fx and cx converged,
    so cy is held at its published value there (as SfM tools hold the principal point by default)."""
    held = []
    for name, c, f, size in (("cx", cam.cx, cam.fx, cam.width), ("cy", cam.cy, cam.fy, cam.height)):
        fov = math.degrees(math.atan((c + 0.5) / f) + math.atan((size - 0.5 - c) / f))
        if fov < min_fov_deg:
            held.append(name)
    return tuple(held)

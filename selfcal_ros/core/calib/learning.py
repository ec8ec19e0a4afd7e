"""The learned path online: after each window round, `learn_steps` gradient steps of the IntrinsicNet and the pose
decoder on the buffered triplets (the loss terms: learned.py), and the learned K as a second estimate that may
veto the geometric move (`cross_check`, HoldReason.DISAGREEMENT).

Why the published K stays the gate's decision over the geometric estimate and not a fusion of the two: the
learned focal lags a solver by tens of rounds and its measured error is ~5 % (bench/results/learned.json), so it
can only say "that move contradicts what the video's photometry says", not where K is (docs/DESIGN.md).
"""
from __future__ import annotations

from dataclasses import replace
from typing import Callable

import numpy as np
import torch

from selfcal_ros.core.calib.estimators import NoProposal
from selfcal_ros.core.calib.estimators.photometric import diverged
from selfcal_ros.core.calib.learned import (LearnedEstimate, bundle_rotations, corner_reprojection, disagreement,
                                            learned_sigma, triplet_corners)
from selfcal_ros.core.calib.nets import TripletNets
from selfcal_ros.core.calib.types import Camera, fmt_camera
from selfcal_ros.core.calib.window_estimator import WindowEstimator
from selfcal_ros.core.cameras.models import PARAM_NAMES
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.gate import GateDecision, HoldReason
from selfcal_ros.core.keyframes import Triplet

Discard = Callable[[list[Triplet], str], None]    # (triplets to drop from the buffer, an event line)


class OnlineLearning:
    def __init__(self, nets: TripletNets, window: WindowEstimator, discard: Discard) -> None:
        self.nets = nets
        self.window = window
        self.discard = discard
        self.net_steps = 0                  # gradient steps since the calibrator was made
        self.restart()

    def restart(self) -> None:
        """A fresh history (the nets themselves are reset by TripletNets.reset)."""
        self._history: list[dict[str, float]] = []   # the learned fx .. cy after each recent round (image px)
        self._steps = 0

    def round(self, train: list[Triplet], stamp: float, size: tuple[int, int]) -> LearnedEstimate | NoProposal | None:
        """learn_steps gradient steps on the training triplets (objective) -> the learned K, a NoProposal for a
        diverged round (learning state rolled back), or None (no triplet to learn on).

        One host sync per round: the losses and the finiteness checks are read once, after the last step."""
        nets, cfg = self.nets, self.nets.config
        if not train:
            return None
        nets.fill_caches(train)
        train = self._drop_nonfinite_depth(train)
        if not train:
            return None
        geo = self._geometry(train)
        # K learns only what the window's rotation excites (on a straight road the photometric loss also falls by
        # drifting an unobserved focal: measured, the shared KITTI 78 frames from the true K, fx -8.4 % in 6 rounds);
        # the pose net adapts either way.
        excited = self.window.excited
        nets.intrinsics.set_frozen(n for n in PARAM_NAMES if n not in excited)
        snapshot = nets.snapshot()
        losses, batch = [], []
        for _ in range(cfg.learn_steps):
            batch = nets.sample(train)
            loss = self.objective(batch, geo)
            nets.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nets.optimizer.step()
            losses.append(loss.detach())
        params = torch.stack([p.detach() for p in nets.intrinsics.raw.values()])
        checked = torch.cat([torch.stack(losses), params]).cpu()     # the round's one host sync
        if not bool(torch.isfinite(checked).all()):
            return diverged(nets, snapshot, cfg.learn_steps - 1, batch)
        self.net_steps += len(losses)
        self._steps += len(losses)
        now = nets.intrinsics.camera().scaled(*size)
        self._history.append(now.as_dict())
        del self._history[:-cfg.aggregate_rounds]
        # The estimate: the median over the recent rounds (one step moves the focal by ~0.5 %, so single rounds wobble)
        camera = PinholeCamera(*size, **{n: float(np.median([v[n] for v in self._history])) for n in PARAM_NAMES})
        sigma, settled = learned_sigma([v["fx"] for v in self._history], cfg.learned_sigma_floor,
                                        cfg.learned_settle)
        return LearnedEstimate(camera, sigma, settled, self._steps, float(checked[0]), float(checked[len(losses) - 1]))

    def anchor(self, camera: Camera) -> None:
        """The learned path restarts its K from a newly published one (and its history, so the next 3 rounds are
        not cross-checked). Why: a gradient-stepped K lags a solver by tens of rounds (bench/results/learned.json),
        and a pose net trained meanwhile against a stale K learns rotations that fit the stale K (rotation and
        focal trade); from the published K, the learned path's drift away from it is what it says."""
        cfg = self.nets.config
        self.nets.intrinsics.set_camera(camera.pinhole.scaled(cfg.net_width, cfg.net_height))
        for p in self.nets.intrinsics.raw.values():
            self.nets.optimizer.state.pop(p, None)
        self._history.clear()

    def cross_check(self, decision: GateDecision, learned: LearnedEstimate, sigma_fx_px: float,
                    published: Camera) -> GateDecision:
        """An accept (or a no-change hold) stands unless the learned focal has settled (learned_sigma) outside the
        span from the published to the geometric focal, by more than max_disagreement_sigmas combined sigmas
        (learned.disagreement); then the round holds with HoldReason.DISAGREEMENT, both estimates in the reason.
        A learned focal still moving vetoes nothing: it has not said where its minimum is."""
        cfg = self.nets.config
        if not learned.settled:
            return decision
        proposal = decision.camera
        k = disagreement(learned.camera.fx, learned.sigma_rel, published.fx, proposal.fx, sigma_fx_px / proposal.fx)
        if k <= cfg.max_disagreement_sigmas:
            return decision
        gap = 100 * (learned.camera.fx / proposal.fx - 1)
        return replace(decision, accepted=False, camera=published, code=HoldReason.DISAGREEMENT, changed=(),
                       reason=f"hold: the learned K (fx {learned.camera.fx:.1f}) and the geometric K (fx "
                              f"{proposal.fx:.1f}) disagree: {gap:+.2f} %, {k:.1f} combined sigma beyond the move "
                              f"from the published fx {published.fx:.1f} (max {cfg.max_disagreement_sigmas:g}); "
                              f"{fmt_camera(published)} kept")

    def objective(self, batch: list[Triplet], geo: dict[int, tuple]) -> torch.Tensor:
        """The learned path's loss on a batch (differentiable in the IntrinsicNet and the pose decoder): photometric
        (min-reprojection, auto-mask, SSIM + L1; the depth is frozen, so its smoothness term is a constant and left
        out) + corner_weight x the corners' Huber reprojection + pose_pull_weight x the Huber (0.5 deg) rotation gap
        to the bundle."""
        nets, cfg = self.nets, self.nets.config
        frames, depth, ident = nets.stack(batch)
        T_prev, T_next, motion = nets.net_poses(batch)     # through the decoder: the pose net learns
        loss = nets.loss(frames, depth, T_prev, T_next, nets.learned(len(batch)), ident)
        K = nets.intrinsics()                                # (3, 3) for the corners
        corner_terms, pull_terms = [], []
        for j, t in enumerate(batch):
            corners, rot = geo[t.id]
            if corners is not None:
                corner_terms += [corner_reprojection(corners[0], T_prev[j], K),
                                 corner_reprojection(corners[1], T_next[j], K)]
            if rot is not None:
                # robust: a bundle pose can be off by a degree where the window restarted
                pull_terms.append(torch.nn.functional.huber_loss(torch.rad2deg(motion[j, :, :3]), torch.rad2deg(rot),
                                                                 delta=0.5, reduction="sum"))
        if corner_terms:
            loss = loss + cfg.corner_weight * torch.stack(corner_terms).mean()
        if pull_terms:
            loss = loss + cfg.pose_pull_weight * torch.stack(pull_terms).mean()
        return loss

    @torch.no_grad()
    def loss(self, triplets: list[Triplet]) -> float:
        """The objective at the nets' current state over `triplets`, without a step: how well the nets fit them."""
        if not triplets:
            return float("nan")
        self.nets.fill_caches(triplets)
        return float(self.objective(triplets, self._geometry(triplets)))

    @torch.no_grad()
    def photometric(self, triplets: list[Triplet]) -> float:
        """Monodepth2's photometric loss of the nets as they stand (the IntrinsicNet's K, the pose net's motion) on
        `triplets`, e.g. held-out ones never trained on."""
        nets = self.nets
        nets.fill_caches(triplets)
        frames, depth, ident = nets.stack(triplets)
        T_prev, T_next, _ = nets.net_poses(triplets)
        return float(nets.loss(frames, depth, T_prev, T_next, nets.learned(len(triplets)), ident))

    def _drop_nonfinite_depth(self, triplets: list[Triplet]) -> list[Triplet]:
        """The triplets whose frozen depth is finite; the others leave the buffer, with an event. Checked once per
        triplet. Why: a NaN depth makes a NaN sampling grid, and grid_sample's backward has crashed the process on
        one (a failing depth backend: a broken ONNX export, fp16 overflow)."""
        new = [t for t in triplets if "depth_ok" not in t.cache]
        if new:                      # one host sync for all the new triplets
            ok = torch.stack([torch.isfinite(t.depth).all() for t in new]).cpu().tolist()
            for t, good in zip(new, ok):
                t.cache["depth_ok"] = good
        bad = [t for t in triplets if not t.cache["depth_ok"]]
        if bad:
            self.discard(bad, f"{len(bad)} triplet(s) with a non-finite depth discarded before learning")
        return [t for t in triplets if t.cache["depth_ok"]]

    def _geometry(self, triplets: list[Triplet]) -> dict[int, tuple]:
        """triplet id -> (its corners tracked into both sources or None, the bundle's (2, 3) rotations or None),
        from the window as the last round left it. The rotations only once the window solves the focal: before
        that its poses sit at the published focal, and rotation trades with the focal (flow ~ f x angle), so a
        pull toward them held the learned focal at a 15 % wrong nominal (measured, turns seed 0). A keyframe's
        tracks do not change once tracked, so a triplet's corners are kept until the tracker rejects more tracks."""
        tracker, bundle = self.window.tracker, self.window.bundle
        poses = bundle.poses if bundle is not None and "fx" in self.window.excited else {}
        size = self.window.track_size
        geo: dict[int, tuple] = {}
        for t in triplets:
            kfs = tuple(f.index for f in t.frames)
            kept = t.cache.get("corners")
            if kept is None or kept[0] != len(tracker.rejected):
                kept = (len(tracker.rejected), triplet_corners(tracker, kfs, t.depth, size) if size[0] else None)
                t.cache["corners"] = kept
            corners = kept[1]
            rot = bundle_rotations(poses, kfs)
            geo[t.id] = (corners, None if rot is None else rot.to(self.nets.device))
        return geo

"""The triplet bundle estimator (the fisheye default until the window takes a Camera): `steps_per_round`
Levenberg-Marquardt iterations of a sparse bundle adjustment over all training triplets (core/bundle.py: tracked
corners, free poses and corner depths, the frozen depth as prior, K shared). Its A/B is photometric: each
held-out triplet's poses and corner depths are fitted to the K judged, then the frozen depth warps."""
from __future__ import annotations

import cv2
import numpy as np
import torch

from selfcal_ros.core.bundle import Tracks, bundle_adjust, track_triplet
from selfcal_ros.core.calib.estimators import NoProposal, Proposal, RoundInput
from selfcal_ros.core.calib.estimators.triplets import TripletEstimator
from selfcal_ros.core.calib.nets import TripletNets
from selfcal_ros.core.calib.types import Camera
from selfcal_ros.core.cameras.models import PARAM_NAMES
from selfcal_ros.core.keyframes import Triplet


class TripletBundleEstimator(TripletEstimator):
    def __init__(self, nets: TripletNets, start: Camera) -> None:
        super().__init__(nets)
        self._ba_camera = start.scaled(nets.config.net_width, nets.config.net_height)   # float64 warm start

    def restart(self, start: Camera) -> None:
        super().restart(start)
        self._ba_camera = start.scaled(self.nets.config.net_width, self.nets.config.net_height)

    def run_round(self, inp: RoundInput) -> Proposal | NoProposal:
        nets, cfg = self.nets, self.nets.config
        nets.fill_caches(inp.train + inp.held)
        used = self._tracked(inp.train)
        if len(used) < 2:
            return NoProposal("fewer than 2 training triplets with enough tracked corners for the bundle adjustment")
        h, w = used[0].frames[1].grey.shape
        free = tuple(n for n in PARAM_NAMES if n in inp.free)
        free += nets.camera_model.shape_names if nets.fisheye and cfg.ba_shape else ()
        fit = bundle_adjust([t.cache["tracks"] for t in used], self._ba_camera.scaled(w, h), free, cfg.aspect_tie,
                            cfg.steps_per_round, cfg.ba_prior_weight, cfg.ba_huber_px)
        raw = fit.camera.scaled(cfg.net_width, cfg.net_height)
        nominal_fx = inp.nominal.scaled(cfg.net_width, cfg.net_height).fx
        # The next round warm-starts here, unless this one ran off (few or bad tracks): then from the published K.
        plausible = abs(raw.fx / nominal_fx - 1) <= cfg.gate.max_deviation
        self._ba_camera = raw if plausible else inp.published.scaled(cfg.net_width, cfg.net_height)
        nets.intrinsics.set_camera(raw)
        loss = self._loss_with_tracks(used, raw)
        rates = {"yaw": float(fit.rotation_deg[1]), "pitch": float(fit.rotation_deg[0])}
        return self.propose(raw, loss, rates, fit.std_relative_to_fx(), inp.train, inp.held, inp.size,
                            cfg.steps_per_round)

    def _tracked(self, triplets: list[Triplet]) -> list[Triplet]:
        """The triplets with bundle tracks, tracking each once at first use (PnP start at the current estimate)."""
        out = []
        for t in triplets:
            if "tracks" not in t.cache:
                greys = tuple(f.grey for f in t.frames)
                if any(g is None or g.shape != greys[1].shape for g in greys):
                    t.cache["tracks"] = None
                else:
                    h, w = greys[1].shape
                    t.cache["tracks"] = track_triplet(greys, t.depth[0].cpu().numpy(), self._ba_camera.scaled(w, h),
                                                      lens=self._lens_at(w, h))
            if t.cache["tracks"] is not None:
                out.append(t)
        return out

    def _lens_at(self, width: int, height: int) -> np.ndarray | None:
        """A fisheye's image circle (net size, from the keyframes) at another size; None for pinhole."""
        lens = self.nets.lens_numpy()
        if lens is None:
            return None
        return cv2.resize(lens.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST) > 0

    def held_out_loss(self, camera: Camera, held: list[Triplet]) -> float:
        """Each held-out triplet's poses and corner depths fitted to `camera` (ab_pose_steps LM iterations, K
        fixed), then scored photometrically; the photometric estimator's score when nothing is tracked."""
        self.nets.fill_caches(held)
        used = self._tracked(held)
        if not used:
            return self.nets.photometric_held_out(camera, held)
        h, w = used[0].frames[1].grey.shape
        fitted = [t.cache["tracks"].copy() for t in used]
        cfg = self.nets.config
        bundle_adjust(fitted, camera.scaled(w, h), (), cfg.aspect_tie, cfg.ab_pose_steps, cfg.ba_prior_weight,
                      cfg.ba_huber_px)
        return self._loss_with_tracks(used, camera, fitted)

    @torch.no_grad()
    def _loss_with_tracks(self, batch: list[Triplet], camera: Camera, tracks: list[Tracks] | None = None,
                          chunk: int = 8) -> float:
        """Mean photometric loss of `camera` on these triplets with bundle-adjusted poses (theirs, or `tracks`), the
        frozen depth warping."""
        nets = self.nets
        tracks = tracks if tracks is not None else [t.cache["tracks"] for t in batch]
        total = 0.0
        for i in range(0, len(batch), chunk):
            part = batch[i:i + chunk]
            frames, depth, ident = nets.stack(part)
            T = torch.zeros(len(part), 2, 4, 4)
            for j, tr in enumerate(tracks[i:i + chunk]):
                T[j, :, :3, :3] = torch.from_numpy(tr.R)
                # The adjusted depths may drift in scale from the frozen depth the warp uses (the prior is weak):
                # the translation is brought to the frozen depth's scale at the corners.
                scale = float(np.exp(np.median(tr.log_depth0 - tr.log_depth)))
                T[j, :, :3, 3] = torch.from_numpy(tr.t * scale)
                T[j, :, 3, 3] = 1.0
            T = T.to(nets.device)
            per = nets.loss(frames, depth, T[:, 0], T[:, 1], nets.net_params(camera, len(part)), ident, reduce=False)
            total += float(per.sum())
        return total / len(batch)

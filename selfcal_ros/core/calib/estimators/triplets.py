"""What the two triplet estimators (photometric, triplet bundle) share: a net-size estimate per round, aggregated as
the median over the last `aggregate_rounds`, with excitation from the motion's rotation rates, cross-checked against
the image geometry's rotation where the keyframes measured it."""
from __future__ import annotations

import math
from collections import deque

import numpy as np

from selfcal_ros.core.calib.estimators import Proposal
from selfcal_ros.core.calib.nets import TripletNets
from selfcal_ros.core.calib.types import Camera
from selfcal_ros.core.cameras.models import PARAM_NAMES
from selfcal_ros.core.gate import observability
from selfcal_ros.core.keyframes import Triplet


class TripletEstimator:
    """The aggregation; subclasses estimate one round and score held-out triplets."""

    def __init__(self, nets: TripletNets) -> None:
        self.nets = nets
        self.held_axes: tuple[str, ...] = ()    # principal-point axes held (photometric, narrow field of view)
        self.round_estimates: deque[Camera] = deque(maxlen=nets.config.aggregate_rounds)
        self._held: list[Triplet] = []

    def restart(self, start: Camera) -> None:
        self.round_estimates = deque(maxlen=self.nets.config.aggregate_rounds)

    def held_out_cost(self, camera: Camera) -> float:
        return self.held_out_loss(camera, self._held) if self._held else float("nan")

    def held_out_loss(self, camera: Camera, held: list[Triplet]) -> float:
        raise NotImplementedError

    def propose(self, raw: Camera, loss: float, rates: dict[str, float], uncertainty: dict[str, float] | None,
                train: list[Triplet], held: list[Triplet], size: tuple[int, int], steps: int) -> Proposal:
        """The round's net-size estimate `raw` -> the aggregated candidate at the image size, with its evidence."""
        cfg = self.nets.config
        names = self.nets.camera_model.param_names
        self.round_estimates.append(raw)
        self._held = held
        med = {n: float(np.median([c.as_dict()[n] for c in self.round_estimates])) for n in names}
        net_candidate = self.nets.camera(med, cfg.net_width, cfg.net_height)
        # Cross-check with image geometry where measured: a parameter counts as excited only when both agree.
        geo = [f.geo_rot for t in train for f in t.frames[1:] if f.geo_rot is not None and "T" not in t.cache]
        if geo:
            g = np.mean(np.array(geo), axis=0)
            rates = {"yaw": min(rates["yaw"], float(g[1])), "pitch": min(rates["pitch"], float(g[0])),
                     "yaw_net": rates["yaw"], "pitch_net": rates["pitch"],
                     "yaw_geometry": float(g[1]), "pitch_geometry": float(g[0])}
        shape = names[len(PARAM_NAMES):]     # a fisheye's shape parameters: observed by any rotation, like cx, cy
        obs = observability(rates, cfg.gate.min_excitation_deg, cfg.aspect_tie, shape)
        obs = {**obs, **{n: False for n in self.held_axes}}  # held for a narrow field of view
        rot = math.hypot(rates["yaw"], rates["pitch"])
        focal = max(rates["pitch"], rates["yaw"])
        excitation = {"fx": focal if cfg.aspect_tie else rates["yaw"], "fy": focal if cfg.aspect_tie else rates["pitch"],
                      "cx": rot, "cy": rot, **{n: rot for n in shape}, **rates}
        return Proposal(net_candidate.scaled(*size), raw.scaled(*size), loss, rates, excitation, obs,
                        uncertainty=uncertainty, steps=steps)

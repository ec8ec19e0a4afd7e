"""The window estimator behind the Estimator protocol: each round tracks the new keyframes and solves the GTSAM
window (core/calib/window_estimator.py); its evidence is per parameter (window rotation, marginal sigma), and its
A/B is the cross-validated reprojection cost on held-out keyframes."""
from __future__ import annotations

from typing import Callable

from selfcal_ros.core.calib.config import CalibratorConfig
from selfcal_ros.core.calib.estimators import NoProposal, Proposal, RoundInput
from selfcal_ros.core.calib.types import Camera, DepthFn
from selfcal_ros.core.calib.window_estimator import NoEvidence, WindowEstimator
from selfcal_ros.core.gate import HoldReason


class WindowRounds:
    held_axes: tuple[str, ...] = ()      # the window holds what its rotation does not excite, round by round
    def __init__(self, window: WindowEstimator, depth_fn: DepthFn, config: Callable[[], CalibratorConfig]) -> None:
        self.window = window
        self.depth_fn = depth_fn
        self.config = config                     # the calibrator's, as set_option leaves it

    def run_round(self, inp: RoundInput) -> Proposal | NoProposal:
        cfg = self.config()
        steps = cfg.steps_per_round              # counted per round, as the triplet estimators count theirs
        ev = self.window.run_round(inp.published, self.depth_fn, inp.free)
        if isinstance(ev, NoEvidence):
            return NoProposal(ev.reason, HoldReason.DIVERGED if ev.diverged else HoldReason.NO_EVIDENCE,
                              steps=steps)
        # A solve that ran off (implausible focal) is no warm start for the next round.
        if abs(ev.candidate.fx / inp.nominal.fx - 1) > cfg.gate.max_deviation:
            self.window.restart_from(inp.published)
        rates = {"yaw": ev.excitation["yaw_rate"], "pitch": ev.excitation["pitch_rate"]}
        excitation = {**ev.excitation, **{f"sigma_{n}_px": v for n, v in ev.sigma_px.items()},
                      "ms_per_keyframe": ev.ms_per_keyframe, "landmarks": float(ev.result.landmarks)}
        return Proposal(ev.candidate, ev.candidate, ev.result.rms_px, rates, excitation, ev.observed,
                        observed=ev.observed, sigma_px=ev.sigma_px, why=ev.why, steps=steps)

    def held_out_cost(self, camera: Camera) -> float:
        return self.window.held_out_cost(camera)

    def restart(self, start: Camera) -> None:
        self.window.restart_from(start)      # the window keeps its tracks, and restarts K from here

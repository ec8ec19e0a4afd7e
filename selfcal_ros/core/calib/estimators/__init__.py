"""The calibrator's estimators behind one protocol (`Estimator`): a round in, a `Proposal` (or why there is none)
out, and the held-out cost the gate's A/B scores a K by.

- window (window.py): GTSAM bundle adjustment of tracks kept across the keyframe window (the pinhole default);
- bundle (triplet_bundle.py): three-view bundle adjustment per triplet (the fisheye default);
- photometric (photometric.py): the IntrinsicNet on Monodepth2's photometric loss.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from selfcal_ros.core.calib.types import Camera
from selfcal_ros.core.gate import HoldReason
from selfcal_ros.core.keyframes import Triplet

ESTIMATORS = ("window", "bundle", "photometric")


@dataclass(frozen=True)
class RoundInput:
    """What a round works on. Cameras at the image size `size` (width, height)."""
    train: list[Triplet]
    held: list[Triplet]
    stamp: float
    published: Camera
    nominal: Camera
    size: tuple[int, int]
    free: tuple[str, ...]               # parameters the round may move (the rest are held)


@dataclass(frozen=True)
class Proposal:
    """A round's candidate K with its evidence, for the gate. Cameras at the image size."""
    candidate: Camera                   # what the gate judges (the window's solve, or a median over rounds)
    raw: Camera                         # this round's own estimate
    loss: float                         # the round's training loss (window: reprojection RMS, px)
    rates: dict[str, float]             # deg per keyframe: "yaw", "pitch" (the gate's rate rule)
    excitation: dict[str, float]        # reported with the estimate
    observable: dict[str, bool]         # reported with the estimate
    observed: dict[str, bool] | None = None     # the estimator's own per-parameter rule (None: the gate's rates)
    sigma_px: dict[str, float] | None = None    # 1-sigma per parameter, image px
    why: dict[str, str] | None = None           # per unobserved parameter: what it lacked
    uncertainty: dict[str, float] | None = None  # 1-sigma relative to fx (the triplet bundle's)
    steps: int = 0                      # optimiser steps the round took


@dataclass(frozen=True)
class NoProposal:
    """A round without a candidate: why (one line, no "hold:" prefix), the hold code, whether it is worth an event,
    and the triplets to drop from the buffer (a non-finite depth that would diverge every round)."""
    reason: str
    code: HoldReason = HoldReason.NO_EVIDENCE
    event: bool = False
    discard: tuple[Triplet, ...] = ()
    steps: int = 0


class Estimator(Protocol):
    held_axes: tuple[str, ...]          # parameters held at the published value since the last restart
    def run_round(self, inp: RoundInput) -> Proposal | NoProposal:
        """One round on the worker thread."""

    def held_out_cost(self, camera: Camera) -> float:
        """The A/B score of `camera` (any size) on the last round's held-out data: lower is better."""

    def restart(self, start: Camera) -> None:
        """Learning restarts from `start` (a reset, a new reference); `held_axes` is set for it."""

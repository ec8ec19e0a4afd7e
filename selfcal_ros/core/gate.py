"""ConfidenceGate: decide whether a candidate K replaces the published one, and say why.

Pure logic (no torch, no ROS) so every rule is unit-testable. A candidate is accepted only when
(1) observability: the motion excited the parameters it changes (DESIGN.md: yaw observes fx, pitch observes fy,
    any rotation observes cx/cy); unobservable parameters keep their published value,
(2) plausibility: every changed parameter is within `max_deviation` of the nominal K,
(3) stability: the last `stable_rounds` candidates agree within `stability_tol`,
(4) an A/B test: the proposal lowers the photometric loss against the published K on held-out triplets.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

from selfcal_ros.core.camera import PinholeCamera

PARAM_NAMES = ("fx", "fy", "cx", "cy")


@dataclass(frozen=True)
class GateConfig:
    stable_rounds: int = 3
    stability_tol: float = 0.005      # spread (max - min) / fx over the stable rounds
    max_deviation: float = 0.3        # fx, fy relative to nominal; cx / width, cy / height
    min_loss_gain: float = 0.0        # relative loss gain the A/B test must exceed
    min_excitation_deg: float = 0.2   # rotation (deg/frame) that makes a parameter observable
    aspect_tie: bool = True           # fy follows fx, so fy is observable whenever fx is
    min_change: float = 0.001         # proposals closer than this (relative to fx) to the published K are held


@dataclass(frozen=True)
class GateDecision:
    accepted: bool
    reason: str
    confidence: float                       # in [0, 1]
    camera: PinholeCamera                   # what is published after this decision
    proposal: PinholeCamera                 # candidate with unobservable parameters kept at published values
    observable: dict[str, bool]
    changed: tuple[str, ...] = ()
    loss_candidate: float | None = None     # A/B losses, None when the decision came before the A/B test
    loss_published: float | None = None
    spread: float | None = None


def observability(excitation: dict[str, float], min_deg: float, aspect_tie: bool) -> dict[str, bool]:
    """Which of fx, fy, cx, cy the motion makes observable. excitation: {"yaw", "pitch"} in deg/frame."""
    yaw, pitch = abs(excitation.get("yaw", 0.0)), abs(excitation.get("pitch", 0.0))
    fx = yaw >= min_deg
    # A rotation scales image offsets about the principal point, so any rotation pins cx and cy.
    rot = math.hypot(yaw, pitch) >= min_deg
    return {"fx": fx, "fy": pitch >= min_deg or (aspect_tie and fx), "cx": rot, "cy": rot}


def _compose(candidate: PinholeCamera, published: PinholeCamera, take: dict[str, bool]) -> PinholeCamera:
    """Candidate values where `take` is true, published values elsewhere (both at the same image size)."""
    c, p = candidate.as_dict(), published.as_dict()
    v = {k: (c[k] if take[k] else p[k]) for k in PARAM_NAMES}
    return PinholeCamera(published.width, published.height, **v)


def _deviation(cam: PinholeCamera, nominal: PinholeCamera, name: str) -> float:
    """Relative deviation of one parameter from the nominal (principal point relative to the image size)."""
    denom = {"fx": nominal.fx, "fy": nominal.fy, "cx": nominal.width, "cy": nominal.height}[name]
    return abs(getattr(cam, name) - getattr(nominal, name)) / denom


def _squash(x: float, half: float) -> float:
    """0 for x <= 0, 0.5 at x = half, -> 1 for large x."""
    return 0.0 if x <= 0 else x / (x + half)


@dataclass
class ConfidenceGate:
    config: GateConfig
    nominal: PinholeCamera
    history: deque = field(default_factory=deque)

    def reset(self, nominal: PinholeCamera | None = None) -> None:
        """Forget the candidate history (and optionally change the nominal the bounds refer to)."""
        if nominal is not None:
            self.nominal = nominal
        self.history.clear()

    def _spread(self, names: list[str]) -> float:
        """Largest (max - min) / mean fx over the history for the given parameters."""
        fx = sum(c.fx for c in self.history) / len(self.history)
        return max((max(getattr(c, n) for c in self.history) - min(getattr(c, n) for c in self.history)) / fx
                   for n in names)

    def decide(self, candidate: PinholeCamera, published: PinholeCamera, excitation: dict[str, float],
               loss_fn: Callable[[PinholeCamera], float]) -> GateDecision:
        """One decision per round. `candidate`, `published`: at the image size; loss_fn(camera) -> held-out loss.

        The candidate always enters the stability history, accepted or not."""
        cfg = self.config
        if published.width != self.nominal.width or published.height != self.nominal.height:
            self.nominal = self.nominal.scaled(published.width, published.height)
        if candidate.width != published.width or candidate.height != published.height:
            candidate = candidate.scaled(published.width, published.height)
        self.history.append(candidate)
        while len(self.history) > cfg.stable_rounds:
            self.history.popleft()

        obs = observability(excitation, cfg.min_excitation_deg, cfg.aspect_tie)
        proposal = _compose(candidate, published, obs)
        rot = math.hypot(excitation.get("yaw", 0.0), excitation.get("pitch", 0.0))
        exc_conf = _squash(rot, cfg.min_excitation_deg)

        def hold(reason: str, conf: float, **kw) -> GateDecision:
            return GateDecision(False, reason, float(min(max(conf, 0.0), 1.0)), published, proposal, obs, **kw)

        excitation_text = (f"yaw {excitation.get('yaw', 0.0):.2f}, pitch {excitation.get('pitch', 0.0):.2f} deg/frame")
        names = [n for n in PARAM_NAMES if obs[n]]
        if not names:
            return hold(f"hold: not observable ({excitation_text} < {cfg.min_excitation_deg:g}); "
                        "fx, fy, cx, cy keep the published values", 0.0)
        kept = [n for n in PARAM_NAMES if not obs[n]]
        kept_text = f"; {', '.join(kept)} not observable, kept" if kept else ""

        for n in names:
            dev = _deviation(proposal, self.nominal, n)
            if dev > cfg.max_deviation:
                return hold(f"hold: implausible {n} = {getattr(proposal, n):.1f}, {100 * dev:.0f} % off nominal "
                            f"{getattr(self.nominal, n):.1f} (max {100 * cfg.max_deviation:.0f} %)", 0.0)

        if len(self.history) < cfg.stable_rounds:
            return hold(f"hold: collecting rounds for stability ({len(self.history)}/{cfg.stable_rounds})",
                        0.5 * exc_conf)
        spread = self._spread(names)
        stab_conf = 1.0 / (1.0 + spread / max(cfg.stability_tol, 1e-12))
        if spread > cfg.stability_tol:
            return hold(f"hold: unstable, spread {100 * spread:.2f} % over {cfg.stable_rounds} rounds "
                        f"> {100 * cfg.stability_tol:.2f} %", math.sqrt(stab_conf * exc_conf) * 0.5, spread=spread)

        change = max(abs(getattr(proposal, n) - getattr(published, n)) for n in names) / published.fx
        changed = tuple(n for n in names if abs(getattr(proposal, n) - getattr(published, n)) / published.fx
                        >= cfg.min_change)
        if change < cfg.min_change:
            return hold(f"hold: candidate within {100 * change:.3f} % of the published K (min change "
                        f"{100 * cfg.min_change:.2f} %)", math.sqrt(stab_conf * exc_conf), spread=spread)

        loss_c, loss_p = float(loss_fn(proposal)), float(loss_fn(published))
        gain = (loss_p - loss_c) / loss_p if loss_p > 0 else 0.0
        conf = (stab_conf * exc_conf * _squash(gain, 0.01)) ** (1.0 / 3.0)
        ab = f"held-out loss {loss_p:.5f} -> {loss_c:.5f} ({-100 * gain:+.2f} %)"
        if not math.isfinite(loss_c) or gain <= cfg.min_loss_gain:
            return hold(f"hold: A/B test failed, {ab}, need a gain > {100 * cfg.min_loss_gain:.2f} %", conf,
                        loss_candidate=loss_c, loss_published=loss_p, spread=spread)
        return GateDecision(True, f"accepted: {ab}; spread {100 * spread:.2f} % over {cfg.stable_rounds} rounds; "
                            f"{excitation_text}; changed {', '.join(changed)}{kept_text}",
                            float(min(max(conf, 0.0), 1.0)), proposal, proposal, obs, changed, loss_c, loss_p, spread)

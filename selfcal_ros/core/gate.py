"""ConfidenceGate: decide whether a candidate K replaces the published one, and say why.

Pure logic (no torch, no ROS) so every rule is unit-testable. A candidate is accepted only when
(1) observability: the motion excited the parameters it changes (rate rule: yaw observes fx, pitch observes fy,
    any rotation observes cx/cy; or the estimator's own per-parameter evidence, `observed`, as the window
    estimator gives it: window rotation about the right axis and a small marginal sigma); unobservable parameters
    keep their published value, and with per-parameter sigmas a parameter moves only `min_change_sigmas` away,
(2) plausibility: every changed parameter is within `max_deviation` of the nominal K,
(3) stability: the last `stable_rounds` candidates agree within `stability_tol`,
(4) certainty (where the estimator gives a relative 1-sigma) and a minimum change `min_change`,
(5) an A/B test: the proposal lowers the held-out loss against the published K (photometric on held-out triplets,
    or the window estimator's cross-validated reprojection cost on held-out keyframes).

Fisheye cameras (FisheyeCamera: ucm / eucm / ds) add their shape parameters: observable with any rotation (like cx,
cy: they bend image offsets about the principal point); plausible within `max_deviation` of the nominal's value
(absolute: they are dimensionless and of order 1); and, for stability and the minimum change, measured by what they
do to the image: the largest pixel displacement over the valid field of view, relative to fx, so that xi and alpha
trading against each other (Double Sphere) do not count as instability. Pinhole decisions are unchanged.
A pinhole lens' k1, k2 (refine_distortion: a DistortedPinhole) are shape parameters in the same way, measured at
the image rim, and with per-parameter sigmas (rim pixels) they move only that many sigmas away.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from enum import Enum
from typing import Callable

from selfcal_ros.core.calib.state import Camera, CalibrationState
from selfcal_ros.core.cameras.models import PARAM_NAMES


@dataclass(frozen=True)
class GateConfig:
    stable_rounds: int = 3
    stability_tol: float = 0.005      # spread (max - min) / fx over the stable rounds
    max_deviation: float = 0.3        # fx, fy relative to nominal; cx / width, cy / height
    min_loss_gain: float = 0.0        # relative loss gain the A/B test must exceed
    min_excitation_deg: float = 0.2   # rotation (deg/frame) that makes a parameter observable
    aspect_tie: bool = True           # fy follows fx, so fy is observable whenever fx is
    min_change: float = 0.001         # proposals closer than this (relative to fx) to the published K are held
    max_uncertainty: float = 0.02     # largest 1-sigma of a changed parameter, relative to fx, where one is estimated
    # With per-parameter sigmas, an accepted parameter moves only when the candidate is this many (inflated)
    # sigmas away. Why half a sigma, not one: the window's last rounds agree from every start, but a one-sigma
    # band kept each start's published value wherever its last accept had left it (turns at 1242x375, four
    # starts: final candidates within 0.01 px in cx, published values 1.24 px apart; bench/NOTES.md session 33).
    min_change_sigmas: float = 0.5
    # Leaving the nominal (a parameter still at its nominal value) takes more evidence than refining an estimate
    # the gate accepted: a parameter departs only this many sigmas away, and the geometric A/B (with per-parameter
    # sigmas) must gain at least min_departure_gain. Why: from the true K, synthetic turns moved fx +5.2 % at
    # 3.6 sigma for a 0.02 % A/B gain, and fx 0.9-2.2 % or cx 4-6 px at 1.5-1.9 sigma (bench/NOTES.md, session 9).
    departure_sigmas: float = 2.5
    min_departure_gain: float = 0.003
    # An accepted value (not the nominal's) is not replaced by one more than this many combined sigmas away (the
    # candidate's and the one it was accepted at): two estimates of one camera that far apart mean the window mixes
    # two cameras or the solve broke, not a refinement. Why: after a sudden 30 px image shift (a knocked mount),
    # synthetic turns at 640x192 refined an accepted fx -2.8 % to +24.4 % (14 sigma; a 5.5 % A/B gain).
    max_refine_sigmas: float = 5.0
    # Refining an accepted window K (no parameter leaving its nominal), the A/B may score the candidate up to this
    # much (relative) above the published K. Why: held-out PnP re-fits absorb a small focal change, so the A/B
    # cannot tell a 0.6 % refinement from the published K, and "any gain" kept the older, worse one. Measured
    # (synthetic corners at 1242x375 with movers, noise and exposure, from 1.1 x f; bench/NOTES.md session 23): seed 5
    # held fx -1.41 % for 10 rounds against candidates at -0.8 %, with held-out costs +0.05..+0.13 % above it.
    refine_loss_tolerance: float = 0.002


class HoldReason(str, Enum):
    """Why a round published what it did: machine-readable; the decision's text is for humans."""
    ACCEPTED = "accepted"
    NOT_OBSERVABLE = "not_observable"
    IMPLAUSIBLE = "implausible"
    COLLECTING = "collecting"
    UNSTABLE = "unstable"
    UNCERTAIN = "uncertain"
    NO_CHANGE = "no_change"
    AB_FAILED = "ab_failed"
    DIVERGED = "diverged"
    NO_EVIDENCE = "no_evidence"       # the estimator produced nothing (too few tracks, a failed solve)
    DISAGREEMENT = "disagreement"     # the learned and the geometric K disagree beyond their combined sigma
    INCONSISTENT = "inconsistent"     # the candidate is far outside the accepted estimate's uncertainty


@dataclass(frozen=True)
class GateDecision:
    accepted: bool
    reason: str
    confidence: float                       # in [0, 1]
    camera: Camera                          # what is published after this decision
    proposal: Camera                        # candidate with unobservable parameters kept at published values
    observable: dict[str, bool]
    changed: tuple[str, ...] = ()
    loss_candidate: float | None = None     # A/B losses, None when the decision came before the A/B test
    loss_published: float | None = None
    spread: float | None = None
    code: HoldReason = HoldReason.NO_EVIDENCE


def observability(excitation: dict[str, float], min_deg: float, aspect_tie: bool,
                  shape: tuple[str, ...] = ()) -> dict[str, bool]:
    """Which of fx, fy, cx, cy (and a fisheye's `shape` parameters) the motion makes observable.
    excitation: {"yaw", "pitch"} in deg/frame."""
    yaw, pitch = abs(excitation.get("yaw", 0.0)), abs(excitation.get("pitch", 0.0))
    fx, fy = yaw >= min_deg, pitch >= min_deg
    if aspect_tie:      # one focal length: either rotation observes it, and fx, fy never part (the aspect holds)
        fx = fy = fx or fy
    # A rotation scales image offsets about the principal point, so any rotation pins cx and cy.
    rot = math.hypot(yaw, pitch) >= min_deg
    return {"fx": fx, "fy": fy, "cx": rot, "cy": rot, **{n: rot for n in shape}}


def names_of(cam: Camera) -> tuple[str, ...]:
    """fx, fy, cx, cy, then a fisheye camera's shape parameters or a lens' k1, k2 (PARAM_NAMES for a pinhole)."""
    return cam.param_names


def _is_shape(name: str) -> bool:
    return name not in PARAM_NAMES


def _compose(candidate: Camera, published: Camera, take: dict[str, bool]) -> Camera:
    """Candidate values where `take` is true, published values elsewhere (both at the same image size)."""
    c = candidate.as_dict()
    return published.with_values({k: c[k] for k in published.as_dict() if take[k]})


def _deviation(cam: Camera, nominal: Camera, name: str) -> float:
    """Relative deviation of one parameter from the nominal (principal point relative to the image size; a
    fisheye's dimensionless shape parameters absolute)."""
    if _is_shape(name):
        return abs(cam.as_dict()[name] - nominal.as_dict()[name])
    denom = {"fx": nominal.fx, "fy": nominal.fy, "cx": nominal.width, "cy": nominal.height}[name]
    return abs(getattr(cam, name) - getattr(nominal, name)) / denom


def _shape_px(a: Camera, b: Camera) -> float:
    """Pixels the shape difference between cameras a and b moves the image by (a fisheye's shape, a lens' k1 and
    k2; 0 for a plain pinhole)."""
    return a.shape_distance_px(b)


def _squash(x: float, half: float) -> float:
    """0 for x <= 0, 0.5 at x = half, -> 1 for large x."""
    return 0.0 if x <= 0 else x / (x + half)


@dataclass
class ConfidenceGate:
    """state: the calibrator's CalibrationState, read (never written) for the nominal the bounds refer to; a
    plain camera is taken as a fixed nominal."""
    config: GateConfig
    state: CalibrationState | Camera
    history: deque = field(default_factory=deque)
    # per parameter: the 1-sigma (image px) the published value was accepted at (none before an accept)
    accepted_sigma: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.state, CalibrationState):
            self.state = CalibrationState(self.state)

    def reset(self) -> None:
        """Forget the candidate history (and the sigmas of the accepts: a new reference, size or start)."""
        self.history.clear()
        self.accepted_sigma.clear()

    @staticmethod
    def _at_nominal(published, nominal) -> dict[str, bool]:
        """Per parameter: whether `published` still holds the nominal's value (the shape parameters together)."""
        p, n = published.as_dict(), nominal.as_dict()
        same = {k: abs(p[k] - n.get(k, math.nan)) <= 1e-9 * max(abs(n.get(k, 1.0)), 1.0) for k in p}
        shape = all(same[k] for k in p if _is_shape(k))
        return {k: shape if _is_shape(k) else same[k] for k in p}

    def _spread(self, names: list[str]) -> float:
        """Largest (max - min) / mean fx over the history for the given parameters; shape parameters together as
        the largest pixel displacement between two candidates' shapes / mean fx."""
        fx = sum(c.fx for c in self.history) / len(self.history)
        spread = max((max(getattr(c, n) for c in self.history) - min(getattr(c, n) for c in self.history)) / fx
                     for n in names if not _is_shape(n)) if any(not _is_shape(n) for n in names) else 0.0
        if any(_is_shape(n) for n in names):
            spread = max(spread, self.shape_spread_px() / fx)
        return spread

    def shape_spread_px(self) -> float:
        """Largest image displacement (px; a lens' k1, k2 at the image rim) between the shapes of two candidates in
        the stability history: the shape's stability in pixels (0 for plain pinholes)."""
        h = list(self.history)
        return max([0.0] + [_shape_px(a, b) for i, a in enumerate(h) for b in h[i + 1:]])

    def decide(self, candidate: Camera, published: Camera, excitation: dict[str, float],
               loss_fn: Callable[[Camera], float], uncertainty: dict[str, float] | None = None,
               observed: dict[str, bool] | None = None, sigma_px: dict[str, float] | None = None,
               why: dict[str, str] | None = None) -> GateDecision:
        """One decision per round. `candidate`, `published`: at the image size; loss_fn(camera) -> held-out loss;
        uncertainty: 1-sigma of the round's estimate per parameter relative to fx (the bundle estimator's), or None.
        observed: per parameter, whether the estimator's own evidence (window rotation, marginal sigma) observes it;
        it replaces the rate rule (1). sigma_px: per-parameter 1-sigma (image pixels): a parameter then moves only
        when the candidate is min_change_sigmas away from the published value. why: text per unobserved parameter.

        The candidate always enters the stability history, accepted or not."""
        cfg = self.config
        nominal = self.state.nominal_at(published.width, published.height)
        if candidate.width != published.width or candidate.height != published.height:
            candidate = candidate.scaled(published.width, published.height)
        self.history.append(candidate)
        while len(self.history) > cfg.stable_rounds:
            self.history.popleft()

        obs = (dict(observed) if observed is not None else
               observability(excitation, cfg.min_excitation_deg, cfg.aspect_tie, names_of(published)[len(PARAM_NAMES):]))
        take = dict(obs)
        at_nominal = self._at_nominal(published, nominal)
        if sigma_px is not None:    # within noise of the published value: keep it (a change must be evidenced)
            c, p = candidate.as_dict(), published.as_dict()
            k = {n: cfg.departure_sigmas if at_nominal[n] else cfg.min_change_sigmas for n in c}
            for n in PARAM_NAMES:
                take[n] = take[n] and abs(c[n] - p[n]) >= k[n] * sigma_px.get(n, math.inf)
            shape_px = _shape_px(published, candidate)
            shape = [n for n in c if _is_shape(n) and n in sigma_px]
            for n in shape:                           # a lens' k1, k2: by the pixels they move
                take[n] = take[n] and shape_px >= k[n] * sigma_px[n]
            if cfg.aspect_tie:
                take["fx"] = take["fy"] = take["fx"] or take["fy"]
            if shape:   # estimated with the focal (they trade): taken with it or not at all, never a focal alone
                group = ("fx", "fy", *shape)
                joint = any(take[n] for n in group) and all(obs[n] for n in group)
                take.update({n: joint for n in group})
        proposal = _compose(candidate, published, take)
        rot = math.hypot(excitation.get("yaw", 0.0), excitation.get("pitch", 0.0))
        exc_conf = _squash(rot, cfg.min_excitation_deg)

        def hold(code: HoldReason, reason: str, conf: float, **kw) -> GateDecision:
            return GateDecision(False, reason, float(min(max(conf, 0.0), 1.0)), published, proposal, obs, code=code,
                                **kw)

        excitation_text = (f"yaw {excitation.get('yaw', 0.0):.2f}, pitch {excitation.get('pitch', 0.0):.2f} deg/frame")
        all_names = names_of(published)
        names = [n for n in all_names if obs[n]]
        if not names:
            because = (", ".join(f"{n}: {why[n]}" for n in all_names if n in why) if why else
                       f"{excitation_text} < {cfg.min_excitation_deg:g}")
            return hold(HoldReason.NOT_OBSERVABLE, f"hold: not observable ({because}); "
                        f"{', '.join(all_names)} keep the published values", 0.0)
        kept = [n for n in all_names if not obs[n]]
        kept_text = f"; {', '.join(kept)} not observable, kept" if kept else ""
        if sigma_px is not None:
            within = [n for n in names if not take[n]]
            kept_text += (f"; {', '.join(within)} within {cfg.min_change_sigmas:g} sigma (of the nominal: "
                          f"{cfg.departure_sigmas:g}), kept" if within else "")

        for n in names:
            dev = _deviation(proposal, nominal, n)
            if dev > cfg.max_deviation and _is_shape(n):
                return hold(HoldReason.IMPLAUSIBLE, f"hold: implausible {n} = {proposal.as_dict()[n]:.4f}, {dev:.3f} off nominal "
                            f"{nominal.as_dict()[n]:.4f} (max {cfg.max_deviation:g})", 0.0)
            if dev > cfg.max_deviation:
                return hold(HoldReason.IMPLAUSIBLE, f"hold: implausible {n} = {getattr(proposal, n):.1f}, {100 * dev:.0f} % off nominal "
                            f"{getattr(nominal, n):.1f} (max {100 * cfg.max_deviation:.0f} %)", 0.0)

        if len(self.history) < cfg.stable_rounds:
            return hold(HoldReason.COLLECTING, f"hold: collecting rounds for stability ({len(self.history)}/{cfg.stable_rounds})",
                        0.5 * exc_conf)
        spread = self._spread(names)
        stab_conf = 1.0 / (1.0 + spread / max(cfg.stability_tol, 1e-12))
        if spread > cfg.stability_tol:
            return hold(HoldReason.UNSTABLE, f"hold: unstable, spread {100 * spread:.2f} % over {cfg.stable_rounds} rounds "
                        f"> {100 * cfg.stability_tol:.2f} %", math.sqrt(stab_conf * exc_conf) * 0.5, spread=spread)

        unsure = {n: v for n, v in (uncertainty or {}).items() if n in names and not v <= cfg.max_uncertainty}
        if unsure:
            text = ", ".join(f"{n} {100 * v:.2f} %" for n, v in unsure.items())
            return hold(HoldReason.UNCERTAIN, f"hold: uncertain, 1-sigma {text} of fx > {100 * cfg.max_uncertainty:.2f} %",
                        math.sqrt(stab_conf * exc_conf) * 0.5, spread=spread)

        if sigma_px is not None:
            jumps = {n: abs(c[n] - p[n]) / math.hypot(
                sigma_px.get(n, math.inf), self.accepted_sigma.get(n, 0.0)) for n in names
                if n in PARAM_NAMES and take[n] and not at_nominal[n]}
            far = {n: v for n, v in jumps.items() if v > cfg.max_refine_sigmas}
            if far:
                text = ", ".join(f"{n} {v:.1f}" for n, v in far.items())
                return hold(HoldReason.INCONSISTENT, f"hold: inconsistent with the accepted estimate ({text} combined "
                            f"sigmas > {cfg.max_refine_sigmas:g}): a changed camera or a broken solve",
                            math.sqrt(stab_conf * exc_conf) * 0.5, spread=spread)

        moved = {n: abs(getattr(proposal, n) - getattr(published, n)) / published.fx for n in names
                 if not _is_shape(n)}
        shape = [n for n in names if _is_shape(n)]
        if shape:                  # the shape parameters together, by the pixels they move
            px = _shape_px(published, proposal) / published.fx
            moved.update({n: px for n in shape if proposal.as_dict()[n] != published.as_dict()[n]})
        change = max(moved.values(), default=0.0)
        changed = tuple(n for n in names if moved.get(n, 0.0) >= cfg.min_change)
        if change < cfg.min_change:
            if sigma_px is not None and not any(take[n] for n in names):
                text = ", ".join(f"{n} {abs(c[n] - p[n]):.2f} < "
                                 f"{k[n] * sigma_px.get(n, math.inf):.2f} px" for n in names)
                return hold(HoldReason.NO_CHANGE, f"hold: candidate within {cfg.min_change_sigmas:g} sigma of the "
                            f"published K, {cfg.departure_sigmas:g} of the nominal ({text})",
                            math.sqrt(stab_conf * exc_conf), spread=spread)
            return hold(HoldReason.NO_CHANGE, f"hold: candidate within {100 * change:.3f} % of the published K (min change "
                        f"{100 * cfg.min_change:.2f} %)", math.sqrt(stab_conf * exc_conf), spread=spread)

        loss_c, loss_p = float(loss_fn(proposal)), float(loss_fn(published))
        gain = (loss_p - loss_c) / loss_p if loss_p > 0 else 0.0
        conf = (stab_conf * exc_conf * _squash(gain, 0.01)) ** (1.0 / 3.0)
        ab = f"held-out loss {loss_p:.5f} -> {loss_c:.5f} ({-100 * gain:+.2f} %)"
        departing = [n for n in changed if at_nominal[n]]
        need = cfg.min_loss_gain
        if sigma_px is not None:
            need = max(need, cfg.min_departure_gain) if departing else need - cfg.refine_loss_tolerance
        if not math.isfinite(loss_c) or gain <= need:
            leaving = f" to leave the nominal's {', '.join(departing)}" if need > cfg.min_loss_gain else ""
            return hold(HoldReason.AB_FAILED, f"hold: A/B test failed, {ab}, need a gain > {100 * need:+.2f} %"
                        f"{leaving}", conf, loss_candidate=loss_c, loss_published=loss_p, spread=spread)
        if sigma_px is not None:
            self.accepted_sigma.update({n: sigma_px[n] for n in changed if n in sigma_px})
        return GateDecision(True, f"accepted: {ab}; spread {100 * spread:.2f} % over {cfg.stable_rounds} rounds; "
                            f"{excitation_text}; changed {', '.join(changed)}{kept_text}",
                            float(min(max(conf, 0.0), 1.0)), proposal, proposal, obs, changed, loss_c, loss_p, spread,
                            HoldReason.ACCEPTED)

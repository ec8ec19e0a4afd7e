"""ConfidenceGate: each of its four rules can hold a candidate, every decision has a reason, confidence in [0, 1]."""
from __future__ import annotations

from pathlib import Path

import pytest

from selfcal_ros.core.calib.config import CalibratorConfig
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.gate import ConfidenceGate, GateConfig, observability

NOMINAL = PinholeCamera(640, 192, 420.0, 420.0, 320.0, 96.0)
GOOD = PinholeCamera(640, 192, 370.0, 370.0, 314.0, 88.0)
TURN = {"yaw": 0.7, "pitch": 0.25}


def lower_for(cam_good: PinholeCamera):
    """A loss that is lowest at cam_good (the A/B test's stand-in)."""
    return lambda cam: 0.02 + abs(cam.fx - cam_good.fx) / 1000 + abs(cam.cx - cam_good.cx) / 1000


def decide_n(gate: ConfidenceGate, cands, published=NOMINAL, excitation=TURN, loss=None):
    loss = loss or lower_for(GOOD)
    return [gate.decide(c, published, excitation, loss) for c in cands]


def test_accepts_stable_better_observable_candidate():
    gate = ConfidenceGate(GateConfig(stable_rounds=3, stability_tol=0.005), NOMINAL)
    ds = decide_n(gate, [GOOD] * 3)
    assert [d.accepted for d in ds] == [False, False, True]
    assert "collecting" in ds[0].reason
    d = ds[-1]
    assert d.camera == GOOD and "accepted" in d.reason
    assert d.loss_candidate < d.loss_published
    assert 0.0 < d.confidence <= 1.0


def test_ab_test_refuses_a_candidate_that_raises_the_loss():
    gate = ConfidenceGate(GateConfig(stable_rounds=2), NOMINAL)
    d = decide_n(gate, [GOOD] * 2, loss=lower_for(NOMINAL))[-1]
    assert not d.accepted and "A/B" in d.reason
    assert d.camera == NOMINAL


def test_an_uncertain_estimate_is_held():
    gate = ConfidenceGate(GateConfig(stable_rounds=1, max_uncertainty=0.01), NOMINAL)
    d = gate.decide(GOOD, NOMINAL, TURN, lower_for(GOOD), uncertainty={"fx": 0.03, "fy": 0.03, "cx": 0.002})
    assert not d.accepted and "uncertain" in d.reason and "fx 3.00 %" in d.reason and "cx" not in d.reason
    assert d.camera == NOMINAL
    d = gate.decide(GOOD, NOMINAL, TURN, lower_for(GOOD), uncertainty={"fx": 0.004, "fy": 0.004, "cx": 0.002})
    assert d.accepted, d.reason


def test_unstable_candidates_are_held():
    gate = ConfidenceGate(GateConfig(stable_rounds=3, stability_tol=0.005), NOMINAL)
    wobble = [GOOD, PinholeCamera(640, 192, 390.0, 390.0, 314.0, 88.0), GOOD]
    d = decide_n(gate, wobble)[-1]
    assert not d.accepted and "unstable" in d.reason and d.spread > 0.005


@pytest.mark.parametrize("excitation", [{"yaw": 0.0, "pitch": 0.0}, {"yaw": 0.05, "pitch": 0.02}])
def test_no_rotation_means_nothing_is_observable(excitation):
    gate = ConfidenceGate(GateConfig(stable_rounds=1), NOMINAL)
    d = decide_n(gate, [GOOD], excitation=excitation)[-1]
    assert not d.accepted and "not observable" in d.reason
    assert d.confidence == 0.0 and d.camera == NOMINAL


def test_unobservable_parameter_keeps_its_published_value():
    # Yaw only, no aspect tie: fx (and cx, cy) observable, fy is not -> fy stays at the published value.
    gate = ConfidenceGate(GateConfig(stable_rounds=1, aspect_tie=False), NOMINAL)
    d = decide_n(gate, [GOOD], excitation={"yaw": 0.7, "pitch": 0.0})[-1]
    assert d.accepted
    assert d.camera.fx == GOOD.fx and d.camera.fy == NOMINAL.fy
    assert "fy not observable, kept" in d.reason


def test_observability_rules():
    assert observability({"yaw": 0.5, "pitch": 0.0}, 0.2, aspect_tie=True) == \
        {"fx": True, "fy": True, "cx": True, "cy": True}
    # Tied, fx and fy are one focal length: pitch observes it as well as yaw, and they are never taken apart.
    assert observability({"yaw": 0.0, "pitch": 0.5}, 0.2, aspect_tie=True) == \
        {"fx": True, "fy": True, "cx": True, "cy": True}
    assert observability({"yaw": 0.0, "pitch": 0.5}, 0.2, aspect_tie=False) == \
        {"fx": False, "fy": True, "cx": True, "cy": True}
    assert observability({"yaw": 0.1, "pitch": 0.1}, 0.2, aspect_tie=False) == \
        {"fx": False, "fy": False, "cx": False, "cy": False}


def test_implausible_candidate_is_held():
    gate = ConfidenceGate(GateConfig(stable_rounds=1, max_deviation=0.3), NOMINAL)
    far = PinholeCamera(640, 192, 700.0, 700.0, 320.0, 96.0)
    d = decide_n(gate, [far], loss=lower_for(far))[-1]
    assert not d.accepted and "implausible fx" in d.reason


def test_tiny_change_is_not_republished():
    gate = ConfidenceGate(GateConfig(stable_rounds=1, min_change=0.001), NOMINAL)
    near = PinholeCamera(640, 192, 420.01, 420.01, 320.0, 96.0)
    d = decide_n(gate, [near], loss=lower_for(near))[-1]
    assert not d.accepted and "within" in d.reason


def test_candidate_at_another_resolution_is_rescaled():
    gate = ConfidenceGate(GateConfig(stable_rounds=1), NOMINAL)
    d = decide_n(gate, [GOOD.scaled(320, 96)])[-1]
    assert d.accepted
    assert (d.camera.width, d.camera.height) == (640, 192)
    assert d.camera.fx == pytest.approx(GOOD.fx) and d.camera.cx == pytest.approx(GOOD.cx)


def test_per_parameter_evidence_moves_only_what_it_observes_beyond_its_sigma():
    """The window estimator's evidence: observed per parameter plus a 1-sigma in pixels. cy is unobserved and keeps
    its value; cx is observed but within half a sigma of the published value and keeps it too; the focal moves. When
    nothing is beyond its sigma, the hold says so (not a 0 % change)."""
    from selfcal_ros.core.gate import HoldReason

    observed = {"fx": True, "fy": True, "cx": True, "cy": False}
    sigma = {"fx": 2.0, "fy": 2.0, "cx": 10.0, "cy": 3.0}
    gate = ConfidenceGate(GateConfig(), NOMINAL)
    for _ in range(3):
        d = gate.decide(GOOD, NOMINAL, TURN, lower_for(GOOD), observed=observed, sigma_px=sigma)
    assert d.accepted, d.reason
    assert d.camera.fx == GOOD.fx and d.camera.cx == NOMINAL.cx and d.camera.cy == NOMINAL.cy
    near = PinholeCamera(640, 192, GOOD.fx + 0.8, GOOD.fy + 0.8, GOOD.cx, GOOD.cy)      # 0.4 sigma
    d = gate.decide(near, d.camera, TURN, lower_for(near), observed=observed, sigma_px=sigma)
    assert not d.accepted and d.code == HoldReason.NO_CHANGE and "within 0.5 sigma" in d.reason, d.reason


def test_an_accepted_value_follows_a_candidate_past_half_a_sigma_and_not_closer():
    """Refining an accepted K: a candidate 0.6 sigma from the published value is taken (the published K follows
    the window's converged candidate), one 0.4 sigma away is held; the 1-sigma band held both (session 33: four
    starts' final candidates agreed within 0.01 px in cx, their published values were 1.24 px apart)."""
    from selfcal_ros.core.gate import HoldReason

    observed = {"fx": True, "fy": True, "cx": True, "cy": False}
    sigma = {"fx": 2.0, "fy": 2.0, "cx": 2.0, "cy": 3.0}
    for cx_off, taken in ((1.2, True), (0.8, False)):               # 0.6 and 0.4 sigma
        published = GOOD.with_values({"cx": GOOD.cx + cx_off})      # an accepted K: no longer the nominal's
        gate = ConfidenceGate(GateConfig(), NOMINAL)
        for _ in range(3):
            d = gate.decide(GOOD, published, TURN, lower_for(GOOD), observed=observed, sigma_px=sigma)
        assert d.accepted == taken, (cx_off, d.reason)
        if taken:
            assert d.camera.cx == GOOD.cx and d.camera.fx == GOOD.fx, d.camera
        else:
            assert d.code == HoldReason.NO_CHANGE and "within 0.5 sigma" in d.reason, d.reason


def test_leaving_the_nominal_takes_more_sigmas_and_a_real_A_B_gain_than_refining_an_accepted_K():
    """With per-parameter sigmas, a parameter still at its nominal value departs only `departure_sigmas` away, and
    only when the geometric A/B gains `min_departure_gain`; an accepted estimate is refined at `min_change_sigmas`.
    The same cx offset (2 sigma) is held against the nominal and taken against an accepted K; a focal 5 sigma away
    whose held-out cost improves by 0.02 % (what synthetic turns did from the true K) is held."""
    from selfcal_ros.core.gate import HoldReason

    observed = {"fx": True, "fy": True, "cx": True, "cy": False}
    sigma = {"fx": 2.0, "fy": 2.0, "cx": 2.0, "cy": 3.0}
    two_sigma_cx = NOMINAL.with_values({"cx": NOMINAL.cx - 4.0})
    gate = ConfidenceGate(GateConfig(), NOMINAL)
    for _ in range(3):
        d = gate.decide(two_sigma_cx, NOMINAL, TURN, lower_for(two_sigma_cx), observed=observed, sigma_px=sigma)
    assert not d.accepted and d.code == HoldReason.NO_CHANGE and "2.5 of the nominal" in d.reason, d.reason
    accepted = NOMINAL.with_values({"fx": 400.0, "fy": 400.0, "cx": 310.0})   # the gate's own earlier estimate
    moved = accepted.with_values({"cx": accepted.cx - 4.0})
    gate = ConfidenceGate(GateConfig(), NOMINAL)
    for _ in range(3):
        d = gate.decide(moved, accepted, TURN, lower_for(moved), observed=observed, sigma_px=sigma)
    assert d.accepted and d.camera.cx == moved.cx and d.changed == ("cx",), d.reason

    far = NOMINAL.with_values({"fx": NOMINAL.fx + 10.0, "fy": NOMINAL.fy + 10.0})
    flat = {far: 0.19448, NOMINAL: 0.19452}    # -0.02 %
    gate = ConfidenceGate(GateConfig(), NOMINAL)
    for _ in range(3):
        d = gate.decide(far, NOMINAL, TURN, lambda c: flat[c], observed=observed, sigma_px=sigma)
    assert not d.accepted and d.code == HoldReason.AB_FAILED and "leave the nominal's fx" in d.reason, d.reason
    d = ConfidenceGate(GateConfig(min_departure_gain=0.0), NOMINAL)
    for _ in range(3):
        dd = d.decide(far, NOMINAL, TURN, lambda c: flat[c], observed=observed, sigma_px=sigma)
    assert dd.accepted, dd.reason


def test_a_refinement_within_the_A_B_tolerance_is_taken_and_a_clearly_worse_one_is_not():
    """Refining an accepted K, the held-out cost may be up to `refine_loss_tolerance` (0.2 %) above the published
    K's (the A/B cannot resolve small focal changes); 0.5 % above is held. Leaving the nominal is unaffected."""
    from selfcal_ros.core.gate import HoldReason

    observed = {"fx": True, "fy": True, "cx": False, "cy": False}
    sigma = {"fx": 2.0, "fy": 2.0, "cx": 10.0, "cy": 10.0}
    accepted = NOMINAL.with_values({"fx": 400.0, "fy": 400.0})
    moved = accepted.with_values({"fx": 405.0, "fy": 405.0})         # 2.5 sigmas: beyond min_change_sigmas
    for worse, taken in ((0.001, True), (0.005, False)):
        cost = {accepted: 0.1, moved: 0.1 * (1.0 + worse)}
        gate = ConfidenceGate(GateConfig(), NOMINAL)
        for _ in range(3):
            d = gate.decide(moved, accepted, TURN, lambda c: cost[c], observed=observed, sigma_px=sigma)
        assert d.accepted == taken, (worse, d.reason)
        if not taken:
            assert d.code == HoldReason.AB_FAILED and "need a gain > -0.20 %" in d.reason, d.reason
    strict = ConfidenceGate(GateConfig(refine_loss_tolerance=0.0), NOMINAL)
    cost = {accepted: 0.1, moved: 0.1001}
    for _ in range(3):
        d = strict.decide(moved, accepted, TURN, lambda c: cost[c], observed=observed, sigma_px=sigma)
    assert d.code == HoldReason.AB_FAILED, d.reason
    leaving = NOMINAL.with_values({"fx": NOMINAL.fx + 10.0, "fy": NOMINAL.fy + 10.0})   # 5 sigmas off the nominal
    cost = {NOMINAL: 0.1, leaving: 0.1001}
    gate = ConfidenceGate(GateConfig(), NOMINAL)
    for _ in range(3):
        d = gate.decide(leaving, NOMINAL, TURN, lambda c: cost[c], observed=observed, sigma_px=sigma)
    assert d.code == HoldReason.AB_FAILED and "leave the nominal's fx" in d.reason, d.reason


def test_a_candidate_far_outside_the_accepted_estimate_is_held_as_inconsistent():
    """After an accept, the gate remembers the sigma it was accepted at. A later stable candidate more than
    `max_refine_sigmas` combined sigmas away (the two estimates cannot both describe one camera: a knocked mount, a
    broken solve) is held with INCONSISTENT, whatever its A/B gain; one 3 sigmas away is refined as before. Without
    an accept in this gate (a resumed published K) only the candidate's sigma counts."""
    from selfcal_ros.core.gate import HoldReason

    observed = {"fx": True, "fy": True, "cx": False, "cy": False}
    sigma = {"fx": 2.0, "fy": 2.0, "cx": 10.0, "cy": 10.0}
    gate = ConfidenceGate(GateConfig(), NOMINAL)
    for _ in range(3):
        d = gate.decide(GOOD, NOMINAL, TURN, lower_for(GOOD), observed=observed, sigma_px=sigma)
    assert d.accepted and gate.accepted_sigma["fx"] == 2.0, d.reason
    jump = GOOD.with_values({"fx": GOOD.fx + 30.0, "fy": GOOD.fy + 30.0})      # 30 / hypot(2, 2) = 10.6 sigmas
    for _ in range(3):
        d = gate.decide(jump, GOOD, TURN, lower_for(jump), observed=observed, sigma_px=sigma)
    assert not d.accepted and d.code == HoldReason.INCONSISTENT and "10.6" in d.reason, d.reason
    step = GOOD.with_values({"fx": GOOD.fx + 8.5, "fy": GOOD.fy + 8.5})        # 3.0 sigmas
    gate.reset()
    assert gate.accepted_sigma == {}
    gate.accepted_sigma["fx"] = gate.accepted_sigma["fy"] = 2.0
    for _ in range(3):
        d = gate.decide(step, GOOD, TURN, lower_for(step), observed=observed, sigma_px=sigma)
    assert d.accepted and d.camera.fx == step.fx, d.reason
    fresh = ConfidenceGate(GateConfig(), NOMINAL)                              # no accept: 15 of its own sigmas
    for _ in range(3):
        d = fresh.decide(jump, GOOD, TURN, lower_for(jump), observed=observed, sigma_px=sigma)
    assert d.code == HoldReason.INCONSISTENT and "15.0" in d.reason, d.reason
    # The node's parameter reaches the gate: with a 20-sigma limit (the parameter table's value) the jump is taken.
    from selfcal_ros.params import load_params_yaml

    table = load_params_yaml(str(Path(__file__).resolve().parents[1] / "launch_configs" / "default.yaml"))
    assert CalibratorConfig.from_params(table).gate.max_refine_sigmas == GateConfig().max_refine_sigmas
    loose = ConfidenceGate(CalibratorConfig.from_params({**table, "max_refine_sigmas": 20.0}).gate, NOMINAL)
    for _ in range(3):
        d = loose.decide(jump, GOOD, TURN, lower_for(jump), observed=observed, sigma_px=sigma)
    assert d.accepted and d.camera.fx == jump.fx, d.reason

"""The window estimator (estimator: window): long corner tracks (core/calib/tracks.py), the GTSAM window bundle
adjustment (core/calib/window_ba.py) and its evidence for the gate (core/calib/window_estimator.py).

One real case of each: exact tracks give back the true K; a patch that moves on its own is rejected by the
epipolar check; the solve is start-independent at 1242x375; replays with movers, noise and exposure, and over a
corner, recalibrate a wrong nominal; the shared real KITTI and EuRoC frames publish nothing worse than the
nominal; frames without texture hold with a reason; a held cy is solved as a nuisance through a large turn,
and observed past 45 deg.
(Turns at 640x192 and straight driving: test_replay.py.) Broad sweeps (seeds, starts, sizes) are in bench/, not here."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from conftest import REPO, run_cli
from selfcal_ros.core.calib.tracks import FrameTracks, TrackerConfig, WindowTracker
from selfcal_ros.core.calib.window_ba import WindowBundle, WindowConfig, WindowResult, rotation_stats
from selfcal_ros.core.calib.window_estimator import Evidence, WindowEstimator
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.data.synthetic import generate

sys.path.insert(0, str(REPO / "bench"))
from fast_turn_probe import window_rounds  # noqa: E402


@pytest.fixture(scope="module")
def turns():
    return generate("turns", 30, 0, 640, 192)


def _exact_tracks(seq, noise_px: float, rng: np.random.Generator) -> WindowTracker:
    """Corners of every 5th frame back-projected with the true depth and projected through the true poses: tracks
    with no tracker error (plus `noise_px` of Gaussian noise), each kept for at most 15 frames."""
    K, (H, W) = seq.K, seq.images.shape[1:3]
    X, born = [], []
    for i in range(0, len(seq.images), 5):
        c = cv2.goodFeaturesToTrack(cv2.cvtColor(seq.images[i], cv2.COLOR_RGB2GRAY), 300, 0.005, 10).reshape(-1, 2)
        d = seq.depth[i][np.round(c[:, 1]).astype(int), np.round(c[:, 0]).astype(int)]
        rays = (np.linalg.inv(K) @ np.c_[c, np.ones(len(c))].T).T * d[:, None]
        T = seq.poses[i]
        X.append(((T[:3, :3] @ rays.T).T + T[:3, 3])[d < 200])
        born += [i] * int((d < 200).sum())
    X, born = np.concatenate(X), np.array(born)
    tr = WindowTracker(window=64)
    for i, T in enumerate(seq.poses):
        pc = (T[:3, :3].T @ (X - T[:3, 3]).T).T
        q = (K @ pc.T).T
        uv = q[:, :2] / q[:, 2:3]
        vis = ((pc[:, 2] > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
               & (born <= i) & (born > i - 15))
        uv = uv[vis] + rng.normal(0.0, noise_px, (int(vis.sum()), 2))
        tr.frames.append(FrameTracks(i, 0.1 * i, np.nonzero(vis)[0].astype(np.int64), uv.astype(np.float32)))
    return tr


def _far_depth(seq):
    """depth_at(keyframe, (N, 2) pixels) -> (N,) the sequence's true depth there, 1.3x too far (a learned depth's
    scale error)."""
    h, w = seq.depth.shape[1:]

    def depth_at(kf: int, pts: np.ndarray) -> np.ndarray:
        u = np.clip(np.round(pts[:, 0]).astype(int), 0, w - 1)
        v = np.clip(np.round(pts[:, 1]).astype(int), 0, h - 1)
        return 1.3 * seq.depth[kf][v, u]
    return depth_at


def test_exact_tracks_give_back_the_true_K_from_a_15_percent_wrong_start(turns):
    """The solver, its gauge and the learned-depth prior (here the true depth, 1.3x too far) add no bias: from
    fx +15 %, cx -12 px, cy +4 px, three warm-started rounds on exact tracks end at the truth."""
    seq = turns
    K = seq.K
    truth = PinholeCamera(640, 192, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    start = PinholeCamera(640, 192, 1.15 * K[0, 0], 1.15 * K[1, 1], K[0, 2] - 12, K[1, 2] + 4)
    tr = _exact_tracks(seq, 0.0, np.random.default_rng(0))

    depth_at = _far_depth(seq)
    ba = WindowBundle(start, WindowConfig(iterations=100))
    for _ in range(3):
        r = ba.solve(tr, depth_at, {f.kf for f in tr.frames})
        assert r.ok, r.reason
    c = r.camera
    assert abs(c.fx / truth.fx - 1) < 0.003, c
    assert abs(c.cx - truth.cx) < 1.0 and abs(c.cy - truth.cy) < 1.0, c
    true_yaw = rotation_stats(list(seq.poses))[0]["yaw"]
    assert true_yaw > 5.0 and abs(r.rotation_range_deg["yaw"] / true_yaw - 1) < 0.05, (r.rotation_range_deg, true_yaw)
    assert all(np.isfinite(v) and v > 0 for v in r.sigma.values())


def test_exact_tracks_over_a_corner_converge_in_one_round_from_a_10_percent_low_start():
    """A badly scaled window (pixels, metres, and priors of 1e-4..1e-3 on the anchor, skew and aspect) must not
    stall its solver. With GTSAM's default damping (lambda times the identity) the multifrontal Cholesky of this
    98 deg corner at 1242x375 was indeterminate below lambda 1e5, each LM iteration ended without a step, and the
    round stopped at fx -3.58 % on exact tracks. Damping scaled by the Hessian's diagonal reaches the truth."""
    seq = generate("corner", 51, 7, 1242, 375)
    K = seq.K
    start = PinholeCamera(1242, 375, 0.9 * K[0, 0], 0.9 * K[1, 1], K[0, 2] + 12, K[1, 2] - 3.5)
    tr = _exact_tracks(seq, 0.0, np.random.default_rng(0))
    depth_at = _far_depth(seq)

    r = WindowBundle(start, WindowConfig()).solve(tr, depth_at, {f.kf for f in tr.frames})
    assert r.ok, r.reason
    c = r.camera
    assert abs(c.fx / K[0, 0] - 1) < 0.003 and abs(c.cx - K[0, 2]) < 1.0 and abs(c.cy - K[1, 2]) < 1.0, c
    assert r.rms_px < 0.05, r.rms_px


def test_a_patch_that_moves_on_its_own_is_rejected(turns):
    """Two frames of a turn, with a textured 120x80 patch pasted 8 px further right and down in the second: the
    static tracks survive, and the epipolar RANSAC rejects the mover's. (A mover sliding along its epipolar lines
    passes this check; the bundle's residual test after each solve is what rejects those.) The feature monitoring
    is off: at a track's first refinement it also ends some static tracks (29 % here), which is not this check."""
    a, b = (cv2.cvtColor(turns.images[i], cv2.COLOR_RGB2GRAY) for i in (10, 11))
    patch = np.random.default_rng(1).integers(0, 255, (80, 120)).astype(np.uint8)
    patch = cv2.GaussianBlur(patch, (5, 5), 1.5)
    a, b = a.copy(), b.copy()
    a[60:140, 100:220] = patch
    b[68:148, 108:228] = patch
    tr = WindowTracker(TrackerConfig(max_misalignment_px=0.0))
    first = tr.add(0, 0.0, a)
    second = tr.add(1, 0.1, b)
    inside = (first.pts[:, 0] > 104) & (first.pts[:, 0] < 216) & (first.pts[:, 1] > 64) & (first.pts[:, 1] < 136)
    mover = set(first.ids[inside].tolist())
    static = set(first.ids[~inside].tolist())
    assert len(mover) >= 10
    kept = set(second.ids.tolist())
    assert len(mover & kept) <= 0.1 * len(mover), "most mover tracks must be rejected"
    assert len(static & kept) >= 0.6 * len(static), "static tracks must survive"
    assert mover & tr.rejected


def _params(tmp: Path, base: str = "synthetic.yaml") -> Path:
    """The launch config `base` with the window estimator, and the learned path off: these replays test the
    geometry, and the learned steps cost ~20 s a replay. Its on/off replays published the same K on every seed
    (bench/results/learned.json); test_replay.py and test_learned.py replay with it on."""
    doc = yaml.safe_load((REPO / "launch_configs" / base).read_text())
    doc["recalibrator"]["ros__parameters"]["estimator"] = "window"
    doc["recalibrator"]["ros__parameters"]["learn_online"] = False
    out = tmp / "window.yaml"
    out.write_text(yaml.safe_dump(doc))
    return out


def _replay(bag: Path, tmp: Path, params: Path) -> dict:
    report = tmp / "r.json"
    out = run_cli("replay", str(bag), "--report", str(report), "-q", "--device", "cpu", "--params", str(params),
                  timeout=600)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    return json.loads(report.read_text())


def _never_worse(r: dict) -> None:
    """No published K has a parameter further from the truth than the nominal's (0.05 px / 0.05 % slack)."""
    truth, nominal = r["truth"], r["initial"]
    for p in r["published"]:
        for n in ("fx", "fy"):
            assert abs(p[n] / truth[n] - 1) <= abs(nominal[n] / truth[n] - 1) + 5e-4, (n, p)
        for n in ("cx", "cy"):
            assert abs(p[n] - truth[n]) <= abs(nominal[n] - truth[n]) + 0.05, (n, p)


def test_replay_shared_kitti_frames_from_10_percent_never_publishes_worse(tmp_path, kitti_drive):
    """78 real frames with little rotation: the window holds (measured: its poses show 0.1-0.5 deg of rotation,
    below what observes any parameter), or what it publishes is closer to the truth in every parameter."""
    bag = tmp_path / "k.mcap"
    out = run_cli("kitti2bag", str(kitti_drive), str(bag), "--nominal-error", "0.1")
    assert out.returncode == 0, out.stderr
    r = _replay(bag, tmp_path, _params(tmp_path, "kitti.yaml"))
    assert abs(r["initial_error"]["fx_pct"]) == pytest.approx(10.0, abs=0.01)
    _never_worse(r)
    assert all(g["reason"] for g in r["gate"])


def test_frames_without_trackable_texture_hold_with_a_reason():
    """Tracks that all die (a fresh noise image every frame) give a hold with a reason, no exception, and the
    published K stays."""
    import torch

    from selfcal_ros.core.calibrator import CalibratorConfig, OnlineCalibrator
    from selfcal_ros.core.model import ModelConfig, SelfCalModel

    torch.manual_seed(0)
    nominal = PinholeCamera(320, 96, 250.0, 250.0, 160.0, 48.0)
    cal = OnlineCalibrator(SelfCalModel(ModelConfig(width=160, height=64)), nominal,
                           CalibratorConfig(net_width=160, net_height=64, estimator="window"))
    rng = np.random.default_rng(0)
    reasons = []
    for i in range(16):
        cal.add_frame(0.1 * i, rng.integers(0, 255, (96, 320, 3)).astype(np.uint8))
        if cal.ready():
            est = cal.run_round()
            reasons.append(est.reason)
            assert not est.accepted
    assert reasons and all(r.startswith("hold:") for r in reasons), reasons
    assert cal.published == nominal


def _solve_from(start: tuple[float, float, float]) -> PinholeCamera:
    """The window estimator alone over turns at 1242x375 (seed 3, 48 frames) from a start (focal scale, cx and cy
    offsets, px) -> its last candidate. The depth is a constant 15 m: the solve is depth-free."""
    seq = generate("turns", 48, 3, 1242, 375)
    K = seq.K
    s, dcx, dcy = start
    cam = PinholeCamera(1242, 375, s * K[0, 0], s * K[1, 1], K[0, 2] + dcx, K[1, 2] + dcy)
    last = len(seq.images) - 1
    ev = [r for r in window_rounds(seq.images, cam, lambda i: i >= 5 and i % 3 == 2 or i == last)
          if isinstance(r, Evidence)]
    assert ev
    return ev[-1].candidate


def test_the_solve_is_start_independent_at_kitti_size():
    """Turns at 1242x375 (seed 3, 48 frames), four starts: 0.85, 0.9, 1.1 and 1.2 x the true focal with the
    principal point 10-20 px off. The window solve is warm-started from each and must end at one K: fx within
    0.3 % and cx within 1 px of each other, and fx within 1 % of the truth. (cy: 1.4 deg of pitch does not observe
    it, so the gate keeps it; its spread is not asserted.) Two starts at a time, one process each (2 cores)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    starts = ((0.85, 20, -10), (0.9, -15, 8), (1.1, 12, 4), (1.2, -20, -5))
    # spawned, not forked: a fork of this process after earlier tests ran GTSAM / torch (their thread pools) can
    # deadlock the children on a lock some thread held at the fork (seen once: both workers waiting forever)
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        ends = list(pool.map(_solve_from, starts))
    truth_fx = generate("turns", 1, 3, 1242, 375).K[0, 0]
    fx = np.array([c.fx for c in ends])
    cx = np.array([c.cx for c in ends])
    assert fx.max() / fx.min() - 1 < 0.003, fx
    assert cx.max() - cx.min() < 1.0, cx
    assert np.all(np.abs(fx / truth_fx - 1) < 0.01), fx / truth_fx - 1


BIG = ("--width", "1242", "--height", "375")
REPLAYS = {   # selfcal synth arguments of the replays run side by side
    "movers": ("--motion", "turns", "--frames", "60", "--nominal-error", "0.15", "--movers", "3", "--noise", "2",
               "--exposure", "0.2", *BIG),
    "corner": ("--motion", "corner", "--frames", "51", "--nominal-error", "0.1", *BIG),
    "true_nominal": ("--motion", "turns", "--frames", "60", "--seed", "13", "--nominal-error", "0")}


@pytest.fixture(scope="module")
def replays(tmp_path_factory) -> dict[str, dict]:
    """The REPLAYS bags synthesised and replayed two at a time (each `selfcal` call is its own process, so the 2
    cores take them in about the time of the longest two) -> name -> replay report."""
    from concurrent.futures import ThreadPoolExecutor

    def run(name: str) -> dict:
        tmp = tmp_path_factory.mktemp(name)
        bag = tmp / f"{name}.mcap"
        out = run_cli("synth", str(bag), *REPLAYS[name])
        assert out.returncode == 0, out.stderr
        return _replay(bag, tmp, _params(tmp))

    with ThreadPoolExecutor(2) as pool:
        return dict(zip(REPLAYS, pool.map(run, REPLAYS)))


def test_replay_with_movers_noise_and_exposure_at_kitti_size(replays):
    """Turns at 1242x375, seed 0, 15 % nominal, with 3 independently moving cars, sensor noise (2 grey levels) and a
    drifting exposure (+-20 %). Measured with the misalignment monitoring at 0.4 px (bench/NOTES.md, sessions
    28-29): fx +0.11 %, cx +1.08 px (from -18 px), cy held at the nominal's +5.2 px; seeds 1-9 fx within 0.75 %,
    cx within 3 px but seed 3's +3.24 px; 40 s."""
    r = replays["movers"]
    e = r["error"]
    assert abs(e["fx_pct"]) < 1.5 and abs(e["cx_px"]) < 3.0, r["final"]
    _never_worse(r)


def test_replay_corner_at_kitti_size_recalibrates_the_focal_and_the_principal_point(replays):
    """A synthetic corner like the held-back real KITTI turn: one 98 deg turn in 51 frames at 1242x375, from a
    10 % wrong nominal (fx +10 %, cx -12.2 px, cy +3.5 px). The turn observes the focal and cx by its yaw and,
    past 45 deg, cy too (1-3 deg of pitch alone would not). Measured (session 34): fx +0.05 %, cx +1.12 px,
    cy +0.99 px, 4 accepts, 38 s; cy held below 45 deg (sessions 7-33) stayed at +3.46 px (session 6, cy free from
    5 deg of rotation: fx -0.54 %, cx -2.59 px; bench/results/history/starts_corner.json has four other starts)."""
    r = replays["corner"]
    e, e0 = r["error"], r["initial_error"]
    assert abs(e["fx_pct"]) < 1.0 and abs(e["cx_px"]) < 3.0, r["final"]
    assert abs(e0["cx_px"]) > 10.0 and r["final"]["cx"] != pytest.approx(r["initial"]["cx"])
    assert r["final"]["cy"] != pytest.approx(r["initial"]["cy"]) and abs(e["cy_px"]) < abs(e0["cy_px"]), r["final"]
    _never_worse(r)
    walls = [g["wall_s"] for g in r["gate"]]                       # bench_starts' time to the first accept
    assert walls[0] > 0 and walls == sorted(walls) and walls[-1] <= r["wall_s"]


def test_replay_from_the_true_K_publishes_nothing_worse(replays):
    """A good nominal stays: turns seed 13 (60 frames, 640x192) from the true K. Before the departure rule the gate
    published fx +5.2 % (3.6 sigma, a held-out gain of 0.02 %) and then +2.2 % (1.9 sigma). Leaving the nominal
    needs 2.5 sigma and a 0.3 % gain. With the LK window scaled to the image (11 px here, 737fb0a) the candidates
    pull less: up to fx +0.98 % (rounds 8-10), ending at -0.27 %; any of them published would have moved the focal
    further from the truth than the issue's 0.5 % bar."""
    from selfcal_ros.core.gate import HoldReason

    r = replays["true_nominal"]
    assert r["initial_error"]["fx_pct"] == 0.0 and len(r["gate"]) > 20
    assert any(abs(g["candidate"]["fx"] / r["truth"]["fx"] - 1) > 0.005 for g in r["gate"])   # the pull is there
    _never_worse(r)
    codes = {g["code"] for g in r["gate"]}
    assert codes <= {c.value for c in HoldReason} and HoldReason.ACCEPTED.value not in codes, codes


def test_replay_shared_euroc_camera_standing_still_moves_nothing(tmp_path):
    """95 real EuRoC frames (752x480 grey), a drone standing still (1.8 px of image motion over the clip), from a
    10 % wrong nominal. With the default keyframe rule no frame of the undistorted clip moves enough to make a
    keyframe; with every frame forced to be one (min_keyframe_motion_px 0), on the raw frames through the real lens,
    the window's rounds run on real sensor noise and vibration and hold: without translation no track has the
    parallax to be triangulated. Either way nothing is published."""
    drive = REPO.parent / "shared" / "data" / "euroc_v101_micro" / "2014_06_25" / "2014_06_25_drive_0001_sync"
    if not drive.is_dir():
        pytest.skip(f"shared EuRoC frames not found at {drive}")
    bag = tmp_path / "euroc.mcap"
    out = run_cli("kitti2bag", str(drive), str(bag), "--camera", "0", "--nominal-error", "0.1")
    assert out.returncode == 0, out.stderr
    params = _params(tmp_path)
    r = _replay(bag, tmp_path, params)
    assert r["rounds"] == 0 and "no round ran" in r["reason"], r["reason"]
    assert r["final"] == pytest.approx(r["initial"])
    doc = yaml.safe_load(params.read_text())
    doc["recalibrator"]["ros__parameters"]["min_keyframe_motion_px"] = 0.0
    params.write_text(yaml.safe_dump(doc))
    # Forced keyframes on the raw frames through the real lens (K_00, plumb_bob D_00, k1 -0.283): the D is held
    # and is what goes out with the K.
    raw = tmp_path / "euroc_raw.mcap"
    out = run_cli("kitti2bag", str(drive), str(raw), "--camera", "0", "--nominal-error", "0.1", "--raw")
    assert out.returncode == 0 and "plumb_bob D -0.283408" in out.stdout, out.stdout + out.stderr
    r = _replay(raw, tmp_path, params)
    assert r["distortion"]["model"] == "plumb_bob" and r["distortion"]["d"][0] == pytest.approx(-0.2834081)
    assert len(r["gate"]) >= 10
    assert not any(g["accepted"] for g in r["gate"])
    assert all("no parallax" in g["reason"] or "not observable" in g["reason"] for g in r["gate"]), \
        [g["reason"] for g in r["gate"]]
    assert r["final"] == pytest.approx(r["initial"])


def test_a_held_cy_is_solved_as_a_nuisance_from_20_deg_of_yaw_and_observed_from_45():
    """bench_odometry_turn's stand-in (seed 33: one 98 deg turn in 51 frames at 1241x376, 3 movers, noise,
    exposure), the window estimator alone from 0.85 x f, cx +20 px, cy -10 px, a round every 5 keyframes. With
    1-3 deg of pitch cy is not observed by its own axis; held at -10 px in the solve it bent the focal: fx +1.07 %
    at the last round (measured, nuisance off). From 20 deg of yaw it is solved as a nuisance (unobserved: the
    gate keeps publishing the old cy); from 45 deg (`cross_rotation_deg`) the turn observes it."""
    seq = generate("corner", 51, 33, 1241, 376, fx=718.856, fy=718.856, cx=607.1928, cy=185.2157, movers=3,
                   noise=2.0, exposure=0.2)
    K = seq.K
    start = PinholeCamera(1241, 376, 0.85 * K[0, 0], 0.85 * K[1, 1], K[0, 2] + 20.0, K[1, 2] - 10.0)
    last = len(seq.images) - 1
    rounds = [r for r in window_rounds(seq.images, start, lambda i: i % 5 == 4 or i == last)
              if isinstance(r, Evidence)]
    mid = [r for r in rounds if 20.0 < r.excitation["yaw"] < 45.0]
    assert mid and not any(r.observed["cy"] for r in mid), [(r.excitation, r.why) for r in mid]
    assert abs(mid[-1].candidate.cy - K[1, 2]) < 5.0, mid[-1].candidate      # solved (unpublished), from -10 px
    out = rounds[-1]
    c = out.candidate
    assert out.excitation["yaw"] > 45.0 and out.excitation["pitch"] < 5.0, out.excitation
    assert out.observed["cy"] and out.observed["fx"], (out.observed, out.why)
    assert abs(c.fx / K[0, 0] - 1) < 0.005, c
    assert abs(c.cy - K[1, 2]) < 3.0, c           # from -10 px


@pytest.mark.parametrize("yaw, cross, seen", [(44.0, 45.0, False), (46.0, 45.0, True), (90.0, float("inf"), False)])
def test_cy_is_observed_by_pitch_or_by_a_turn_past_cross_rotation_deg(yaw: float, cross: float, seen: bool):
    """The evidence rule alone: 1.5 deg of pitch never observes cy, a yaw of `cross_rotation_deg` does (cx, on
    its own axis, is observed throughout)."""
    cam = PinholeCamera(640, 192, 360.0, 360.0, 320.0, 96.0)
    res = WindowResult(cam, {"fx": 0.5, "fy": 0.5, "cx": 0.2, "cy": 0.2}, {"yaw": yaw, "pitch": 1.5, "roll": 0.5},
                       {"yaw": 2.0, "pitch": 0.1, "roll": 0.1}, 20, 400, 4000, 0.3, 1.0)
    ev = WindowEstimator(cross_rotation_deg=cross)._evidence(res, cam.scaled(1280, 384), 10.0)
    assert ev.observed["cx"] and ev.observed["fx"], ev.why
    assert ev.observed["cy"] is seen, ev.why
    assert seen or "deg of rotation" in ev.why["cy"]

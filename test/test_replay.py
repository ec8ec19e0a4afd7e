"""`selfcal replay` with the bundled default model: synthetic turns recalibrate a 15 % wrong nominal K; straight
and stationary motion publish nothing but the nominal, and say why; the shared KITTI frames run through with a
reason for every gate decision. The report follows DESIGN.md §3."""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from conftest import REPO, run_cli
from selfcal_ros.train import default_model_path

SYNTH = str(REPO / "launch_configs" / "synthetic.yaml")
# The bundled model by default; SELFCAL_TEST_MODEL points the tests at another checkpoint (e.g. a newer training run).
MODEL = Path(os.environ.get("SELFCAL_TEST_MODEL") or default_model_path())
KEYS = {"frames", "steps", "wall_s", "initial", "truth", "final", "error", "published", "gate"}


@pytest.fixture(autouse=True)
def _needs_model():
    if not MODEL.is_file():
        pytest.skip(f"model not found at {MODEL}")


def synth(tmp: Path, motion: str, frames: int, error: float = 0.15, seed: int = 0) -> Path:
    bag = tmp / f"{motion}.mcap"
    out = run_cli("synth", str(bag), "--motion", motion, "--frames", str(frames), "--nominal-error", str(error),
                  "--seed", str(seed))
    assert out.returncode == 0, out.stderr
    return bag


def replay(bag: Path, tmp: Path, *extra: str) -> dict:
    report = tmp / f"{bag.stem}.json"
    out = run_cli("replay", str(bag), "--report", str(report), "--plot", str(tmp / f"{bag.stem}.png"), "-q",
                  "--device", "cpu", "--model", str(MODEL), *extra, timeout=400)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    r = json.loads(report.read_text())
    assert KEYS <= set(r)
    assert (tmp / f"{bag.stem}.png").stat().st_size > 10_000
    return r


def test_turns_recalibrate_a_15_percent_short_nominal(tmp_path):
    """Seed 2, whose nominal is 15 % short, through the default (window) estimator with the report's plot (the
    other seeds, both signs, are in bench/results/window.json). Measured (session 33): fx +0.19 %, cx +2.56 px (the
    nominal's +9.4; observed at 640x192 since the refinement runs there, session 31), cy keeps the nominal's +2.7 px
    (1.4 deg of pitch does not observe it). No published K has a parameter worse than the nominal's."""
    r = replay(synth(tmp_path, "turns", 60, seed=2), tmp_path, "--params", SYNTH)
    assert abs(r["initial_error"]["fx_pct"]) == pytest.approx(15.0, abs=0.01)
    e, e0 = r["error"], r["initial_error"]
    assert abs(e["fx_pct"]) < 1.0 and abs(e["fy_pct"]) < 1.0, r["final"]
    for p in r["published"]:                   # no published parameter is worse than the nominal's
        for n in ("fx", "fy"):
            assert abs(p[n] / r["truth"][n] - 1) <= abs(r["initial"][n] / r["truth"][n] - 1) + 5e-4, p
        assert abs(p["cx"] - r["truth"]["cx"]) <= abs(e0["cx_px"]) + 0.05, p
        assert abs(p["cy"] - r["truth"]["cy"]) <= abs(e0["cy_px"]) + 0.05, p
    assert any(g["accepted"] for g in r["gate"])
    assert set(r["published"][0]) >= {"t", "fx", "fy", "cx", "cy", "confidence"}


@pytest.mark.parametrize("motion, frames, why", [("straight", 30, "not observable"),
                                                 ("stationary", 20, "no round ran")])
def test_unexciting_motion_publishes_only_the_nominal(tmp_path, motion, frames, why):
    r = replay(synth(tmp_path, motion, frames), tmp_path, "--params", SYNTH)
    assert len(r["published"]) == 1 and r["final"] == r["initial"]
    assert not any(g["accepted"] for g in r["gate"])
    assert why in r["reason"]
    assert all(g["reason"].startswith("hold") for g in r["gate"])


def test_kitti_frames_from_a_10_percent_short_nominal_publish_nothing_worse(tmp_path, kitti_drive):
    """The 78 shared real KITTI frames (little rotation) from a nominal 10 % short (cx 12.2 px, cy 3.5 px off;
    kitti2bag --nominal-error 0.1 --seed 2; the 10 % long one is test_window's): every decision has a reason and
    a confidence, and no published K has a parameter further from the truth (P_rect_02) than the nominal's.
    Measured: nothing is published (0.4 deg of rotation observes nothing)."""
    from test_window import _never_worse

    bag = tmp_path / "kitti.mcap"
    out = run_cli("kitti2bag", str(kitti_drive), str(bag), "--nominal-error", "0.1", "--seed", "2")
    assert out.returncode == 0, out.stderr
    r = replay(bag, tmp_path, "--params", str(REPO / "launch_configs" / "kitti.yaml"))
    assert r["frames"] == 78 and r["initial"]["fx"] == pytest.approx(649.38, abs=0.01)
    assert r["truth"]["fx"] == pytest.approx(721.5377, abs=0.01)
    assert r["gate"], r["reason"]
    assert all(isinstance(g["reason"], str) and g["reason"] for g in r["gate"])
    assert all(0.0 <= g["confidence"] <= 1.0 for g in r["gate"])
    _never_worse(r)

"""Live: `selfcal demo` synthesises a `turns` bag (15 % wrong nominal K), runs the recalibrator node in its own
process and ROS_DOMAIN_ID, plays the bag into it with `selfcal play`, and reads /camera/camera_info_calibrated.
Uses the bundled default model (skips, saying so, when it is absent)."""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from conftest import run_cli
from selfcal_ros.train import default_model_path


def test_live_node_publishes_a_better_calibration_at_image_resolution(ros_env, tmp_path):
    model = Path(os.environ.get("SELFCAL_TEST_MODEL") or default_model_path())
    if not model.is_file():
        pytest.skip(f"model not found at {model}")
    out = run_cli("demo", "--model", str(model), "--out", str(tmp_path / "demo"), "--frames", "60", "--idle-rounds", "12",
                  "--timeout", "200", "--json", str(tmp_path / "r.json"), env=ros_env, timeout=300)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["image_size"] == [640, 192]                 # K and P at the incoming image resolution
    assert r["published"] >= 1
    assert r["rounds"] > 0 and r["reason"]               # /diagnostics carried rounds and the gate's reason
    assert "calibrated" in out.stdout and "truth" in out.stdout
    # the calibrated K beats the nominal on fx (the gate accepted something better than the 15 % wrong start)
    assert abs(r["error"]["fx_pct"]) < abs(r["nominal_error"]["fx_pct"]), (r["error"], r["reason"])
    # under the aspect tie fy comes with it (the synthetic nominal keeps the pixel aspect)
    assert abs(r["error"]["fy_pct"]) < abs(r["nominal_error"]["fy_pct"]), (r["error"], r["reason"])

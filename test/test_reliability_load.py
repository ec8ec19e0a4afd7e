"""Reliability, load row (RELIABILITY.md): bench/bench_load.py's harness for a few seconds, small images and the
tiny model, so the suite checks the harness and the node's bounds, not the timing goals (the 10-minute 30 Hz
1242x375 run is in RELIABILITY.md with its command)."""
from __future__ import annotations

import json
import math
import subprocess
import sys

from conftest import REPO
from test_node_services import tiny_model  # noqa: F401  (fixture)


def test_load_harness_short_run(ros_env, tmp_path, tiny_model):  # noqa: F811
    out = tmp_path / "load.json"
    cmd = [sys.executable, str(REPO / "bench" / "bench_load.py"), "--seconds", "8", "--rate", "30", "--width", "320",
           "--height", "96", "--model", str(tiny_model), "--node-param", "net_width:=64", "--node-param",
           "net_height:=64", "--domain-id", ros_env["ROS_DOMAIN_ID"], "--out", str(out)]
    p = subprocess.run(cmd, env=ros_env, capture_output=True, text=True, timeout=120, cwd=REPO)
    assert p.returncode == 0, p.stderr[-2000:]
    r = json.loads(out.read_text())
    assert r["sent"] > 150 and r["received"] > 0                       # frames reached the node
    assert r["sent"] == r["received"] + r["lost_before_node"]          # every frame is accounted for
    assert 1 <= r["queue_peak"] <= r["queue_size"] == 8                 # the queue stayed bounded
    assert r["buffer"] <= 64 and r["calibrator_frames"] > 0
    assert math.isfinite(r["callback_ms_p99"]) and math.isfinite(r["executor_lag_ms_max"])
    assert len(r["samples"]) >= 6 and all(s["rss_mb"] > 0 for s in r["samples"])
    assert r["node_alive_at_end"] and r["node_exit_code"] == 0 and r["worker_restarts"] == 0
    assert set(r["goals"]) >= {"queue_bounded", "rss_flat_within_5pct", "executor_lag_below_100ms"}

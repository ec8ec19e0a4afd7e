"""Smoke test of the benchmark harness (bench/compare.py, bench/colmap.py): a tiny synthetic sequence, both methods.

The full benchmark is not a test; this checks that the one command produces well-formed per-method results, that
COLMAP calibrates an easy sequence with finite numbers, and that `selfcal replay` is really exercised (with a
small untrained checkpoint and a few steps, so the test does not depend on the bundled model or take minutes).
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))

METHOD_KEYS = {"ran", "produced_calibration", "error", "reason"}


def test_run_measured_reports_the_childs_peak_rss(tmp_path: Path) -> None:
    from measure import run_measured

    code = "import numpy as np; a = np.ones(40_000_000); print(a.sum())"  # ~305 MiB touched
    m = run_measured([sys.executable, "-c", code], timeout_s=60, log_dir=tmp_path)
    assert m.returncode == 0, m.stderr
    assert m.stdout.strip() == "40000000.0"
    assert 250 < m.peak_rss_mb < 2000
    assert m.wall_s > 0 and not m.timed_out


def test_run_measured_kills_on_timeout(tmp_path: Path) -> None:
    from measure import run_measured

    m = run_measured([sys.executable, "-c", "import time; time.sleep(30)"], timeout_s=0.5, log_dir=tmp_path)
    assert m.timed_out and m.returncode != 0
    assert m.wall_s < 10


def test_colmap_pixel_convention_and_error_sign() -> None:
    from colmap import from_colmap, k_error, to_colmap

    k = {"fx": 400.0, "fy": 390.0, "cx": 319.5, "cy": 95.25}
    assert to_colmap(k) == [400.0, 390.0, 320.0, 95.75]  # COLMAP's pixel centres are at +0.5
    assert from_colmap(to_colmap(k)) == k
    e = k_error({"fx": 440.0, "fy": 351.0, "cx": 320.5, "cy": 90.25}, k)
    assert e == pytest.approx({"fx_pct": 10.0, "fy_pct": -10.0, "cx_px": 1.0, "cy_px": -5.0})
    assert k_error({"fx": math.nan, "fy": 1.0, "cx": 1.0, "cy": 1.0}, k) is None


def test_compare_smoke_both_methods(tmp_path: Path) -> None:
    import torch

    from compare import replay_available
    from selfcal_ros.core.model import ModelConfig, SelfCalModel

    torch.manual_seed(0)
    ckpt = tmp_path / "tiny.pt"
    SelfCalModel(ModelConfig(width=320, height=96)).save_checkpoint(ckpt)
    params = tmp_path / "tiny.yaml"
    params.write_text("recalibrator:\n  ros__parameters:\n    device: cpu\n    steps_per_round: 2\n"
                      "    keyframes_per_round: 3\n    idle_rounds: 0\n")
    out, md = tmp_path / "compare.json", tmp_path / "BENCHMARKS.md"
    cmd = [sys.executable, str(REPO / "bench" / "compare.py"), "--quick", "--only", "synth-turns-s0",
           "--frames", "10", "--max-features", "1024", "--no-diagnose", "--budget", "0", "--timeout", "120",
           "--out", str(out), "--benchmarks-md", str(md), "--workdir", str(tmp_path / "work"),
           "--replay-args", f"--params {params} --model {ckpt}"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=180, cwd=REPO)
    assert p.returncode == 0, p.stderr[-2000:]

    doc = json.loads(out.read_text())
    assert {"date", "command", "cpu", "pycolmap", "torch"} <= set(doc["meta"])
    (row,) = doc["datasets"]
    assert row["name"] == "synth-turns-s0-640x192" and row["frames"] == 10 and not row["skipped"]
    assert row["nominal_error"]["fx_pct"] == pytest.approx(10.0, abs=1e-6) or \
        row["nominal_error"]["fx_pct"] == pytest.approx(-10.0, abs=1e-6)
    for name in ("colmap", "selfcal"):
        assert METHOD_KEYS <= set(row["methods"][name]), name

    cm = row["methods"]["colmap"]
    assert cm["ran"] and cm["produced_calibration"], cm.get("reason")
    assert all(math.isfinite(cm[k]) for k in ("fx", "fy", "cx", "cy", "reproj_px", "wall_s", "peak_rss_mb"))
    assert cm["registered"] >= 3 and cm["reproj_px"] > 0 and cm["peak_rss_mb"] > 10
    # an easy sequence from a 10 % wrong start: measured fx +3.7 % (10 frames); a collapsed run ends 40 % off
    assert abs(cm["error"]["fx_pct"]) < 8

    sc = row["methods"]["selfcal"]
    assert replay_available() is None      # this package has `selfcal replay`: it must really have run, scored
    assert sc["ran"] and sc["returncode"] == 0, sc.get("reason")
    assert sc["steps"] > 0 and sc["frames"] == 10
    assert all(math.isfinite(sc["final"][k]) for k in ("fx", "fy", "cx", "cy"))
    assert set(sc["error"]) == {"fx_pct", "fy_pct", "cx_px", "cy_px"}
    assert sc["wall_s"] > 0 and sc["peak_rss_mb"] > 10

    text = md.read_text()
    assert "selfcal vs COLMAP" in text and "synth-turns-s0-640x192" in text and "| colmap |" in text


def test_run_selfcal_without_replay_says_why_and_runs_nothing(tmp_path: Path, monkeypatch) -> None:
    """The harness's other branch (a tree without `selfcal replay`): no child is started, the row says why."""
    import compare

    monkeypatch.setattr(compare, "replay_available", lambda: "`selfcal replay` is not available yet")
    monkeypatch.setattr(compare, "run_measured", lambda *a, **k: pytest.fail("no child may run"))
    out = compare.run_selfcal(tmp_path / "b.mcap", None, tmp_path, {}, 10.0, [])
    assert out == {"ran": False, "reason": "`selfcal replay` is not available yet", "produced_calibration": False,
                   "error": None}


def test_summary_and_report_from_a_results_document(tmp_path: Path) -> None:
    import compare
    import report

    ok = {"ran": True, "returncode": 0, "produced_calibration": True, "wall_s": 10.0, "peak_rss_mb": 100.0,
          "error": {"fx_pct": -2.0, "fy_pct": 1.0, "cx_px": 3.0, "cy_px": -1.0}, "registered": 30, "images": 30}
    held = {"ran": True, "returncode": 0, "produced_calibration": False, "wall_s": 20.0, "peak_rss_mb": 500.0,
            "error": {"fx_pct": 10.0, "fy_pct": -10.0, "cx_px": -31.0, "cy_px": 9.0}, "steps": 140, "rounds": 14,
            "accepted": 0, "reason": "no accepted calibration (hold: unstable)"}
    failed = {"ran": True, "returncode": 2, "produced_calibration": False, "wall_s": 3.0, "peak_rss_mb": 90.0,
              "error": None, "reason": "selfcal replay failed (exit 2: no model)"}
    rows = [{"name": f"synth-turns-s{i}-640x192", "kind": "synth", "motion": "turns", "seed": i, "width": 640,
             "height": 192, "frames": 30, "skipped": None, "nominal_error": ok["error"],
             "methods": {"colmap": dict(ok), "selfcal": dict(held if i else failed)}} for i in range(3)]
    rows.append({"name": "kitti-x", "kind": "kitti", "motion": "drive", "seed": 0, "width": 1, "height": 1,
                 "frames": 0, "skipped": "shared KITTI frames not found", "methods": {}})
    summ = compare.summarise(rows)
    assert summ["colmap"]["runs"] == 3 and summ["colmap"]["calibrations"] == 3
    assert summ["colmap"]["median_abs_fx_pct"] == pytest.approx(2.0)
    # A held run counts as a run without a calibration; a failed run is counted apart, never averaged in.
    sc = summ["selfcal"]
    assert (sc["runs"], sc["failed"], sc["calibrations"]) == (2, 1, 0)
    assert sc["median_abs_fx_pct"] is None and sc["median_wall_s"] == 20.0

    results = tmp_path / "results"
    results.mkdir()
    (results / "compare.json").write_text(json.dumps({"meta": {"date": "d", "command": "c", "cores": 2},
                                                      "datasets": rows, "summary": summ}))
    (results / "train.json").write_text(json.dumps({"speed": [{"encoder": 18, "height": 96, "width": 320,
                                                               "batch": 2, "images_per_s": 0.27}]}))
    text = report.render(results)
    assert "| synth-turns-s1-640x192 | selfcal | no | +10.00 |" in text
    assert "skipped" in text and "shared KITTI frames not found" in text
    assert "training throughput" in text and "0.27 images/s" in text
    assert "bench/results/node.json` not present" in text


def test_budget_stops_handing_out_time() -> None:
    from compare import Budget

    assert Budget(0).timeout(300) == 300            # 0 = unbounded
    assert Budget(100).timeout(300) <= 100
    assert Budget(5, floor_s=15).timeout(300) is None


def test_benchmarks_md_shows_no_stale_result_as_current() -> None:
    """Every bench/results/*.json has a freshness line in BENCHMARKS.md, and a line that says `current` is
    current: git shows no change, since the commit it was measured at, to the selfcal_ros/ files its bench runs
    (bench/freshness.py). Regenerate with `python bench/report.py` after a code change."""
    import re

    from freshness import MARK, result_status

    lines = [line for line in (REPO / "BENCHMARKS.md").read_text().splitlines() if line.startswith(MARK)]
    sources = {m.group(1) for line in lines if (m := re.search(r"\(`(bench/results/[^`]+)`\)", line))}
    assert sources >= {f"bench/results/{p.name}" for p in (REPO / "bench" / "results").glob("*.json")}, sources
    for line in lines:
        if ": current (" not in line:
            continue
        source = re.search(r"\(`(bench/results/[^`]+)`\)", line)
        assert source, line
        state, changed = result_status(json.loads((REPO / source.group(1)).read_text()))
        assert state in ("current", "unknown"), f"{line}: {changed} file(s) it runs changed since"


def test_freshness_tells_current_from_stale() -> None:
    from freshness import mark, recorded_commit, status

    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    first = subprocess.run(["git", "rev-list", "--max-parents=0", "HEAD"], cwd=REPO, capture_output=True,
                           text=True).stdout.split()[0]
    assert recorded_commit({"commit": head}) == head and recorded_commit({"meta": {"git": "abc"}}) == "abc"
    assert status(head)[0] == "current"         # HEAD against HEAD (selfcal_ros/ as committed)
    assert status(first) == ("stale", status(first)[1]) and status(first)[1] > 0
    assert status(None) == ("stale", -1) and status("0" * 40)[0] == "unknown"
    assert "**stale**" in mark("x.json", {}) and mark("x.json", {"commit": head}).endswith("unchanged since)")


def test_freshness_counts_only_the_code_a_bench_runs() -> None:
    """The window bench replays through `selfcal` (cli.py and every command, by their imports); the node bench
    starts `recalibrator`. 40e0a60 changed node.py alone: stale for the node bench and for the whole tree, not for
    the window bench. dbe1aeb changed only MODEL.md there: nothing is stale."""
    from freshness import code_of, depends_on, script_of, status

    window = depends_on(REPO / "bench" / "bench_window.py")
    node = depends_on(REPO / "bench" / "bench_node.py")
    assert {"selfcal_ros/cli.py", "selfcal_ros/commands/replay.py", "selfcal_ros/core/calib/window_ba.py",
            "selfcal_ros/core/__init__.py"} <= window
    assert "selfcal_ros/node.py" not in window and "selfcal_ros/node.py" in node
    assert any(f.startswith("selfcal_ros/assets/") for f in window)          # the bundled model
    doc = {"commit": "60694b9", "command": "python bench/bench_window.py --seeds 0"}
    assert script_of(doc) == REPO / "bench" / "bench_window.py" and code_of(doc) == window
    assert code_of({"command": "python bench/reliability.py --junit x.xml"}) is None     # the suite: all of it
    assert code_of({"command": "python -c pass"}) is None
    assert status("60694b9", files=window, until="40e0a60") == ("current", 0)
    assert status("60694b9", files=node, until="40e0a60") == ("stale", 1)
    assert status("60694b9", until="40e0a60") == ("stale", 1)
    assert status("b1257ca", until="dbe1aeb") == ("current", 0)    # it changed a document of selfcal_ros/ only


def test_reliability_md_is_the_rendering_of_its_table_and_the_recorded_run() -> None:
    """RELIABILITY.md is generated: the fault table (bench/reliability_table.yaml) with each row's result from the
    recorded run of its tests (bench/results/reliability.json). Every test a row names exists in test/, and a row
    says pass only when the run passed all of its tests."""
    import ast

    import reliability

    from freshness import status

    sections = reliability.table()
    run = json.loads(reliability.RESULTS.read_text())
    doc = (REPO / "RELIABILITY.md").read_text()
    run_line = doc[doc.index("## Test run"):]      # the load section above has a freshness mark of its own
    shown = next(k for k, v in reliability.FRESH.items() if v in run_line)
    assert doc == reliability.render(sections, run, shown), \
        "RELIABILITY.md is not the rendering of its sources: run `python bench/reliability.py`"
    assert shown != "current" or status(run["commit"])[0] == "current", "a stale run is shown as current"
    defined = {f"{p.name}::{n.name}" for p in (REPO / "test").glob("test_*.py")
               for n in ast.walk(ast.parse(p.read_text())) if isinstance(n, ast.FunctionDef)}
    named = reliability.row_tests(sections)
    missing = sorted({t for names in named.values() for t in names} - defined)
    assert not missing, missing
    assert all(names for r in (r for s in sections for r in s["rows"]) if not r.get("untestable")
               for names in [named[r["id"]]])
    failed = dict(run["outcomes"], **{"test_x.py::test_y": "failed"})
    row = {"id": "t", "case": "c", "expected": "e", "tests": "`test_x.py::test_y`"}
    out = reliability.render([{"section": "s", "rows": [row]}], {**run, "outcomes": failed})
    assert "| t | c | e | `test_x.py::test_y` | **test_y: failed** |" in out

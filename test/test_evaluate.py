"""Eigen-protocol metrics against hand-computed values, the crop and range rules, K error, and `selfcal evaluate`."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from selfcal_ros.assets_path import default_model_path
from selfcal_ros.evaluate.metrics import (DepthMetricAccumulator, eigen_image_metrics, garg_crop_mask,
                                          intrinsics_error)
from selfcal_ros.evaluate.report import format_table
from train_helpers import tiny_checkpoint  # noqa: F401  (fixture)


def test_metrics_equal_hand_computed_values_on_a_toy_map():
    gt = np.array([[1.0, 2.0], [4.0, 8.0]])
    pred = np.array([[1.0, 2.0], [4.0, 12.0]])  # one pixel 1.5x too far; medians equal (3 and 3): ratio 1
    m, ratio = eigen_image_metrics(pred, gt, crop="none")
    assert ratio == pytest.approx(1.0)
    assert m["abs_rel"] == pytest.approx((4 / 8) / 4)
    assert m["sq_rel"] == pytest.approx((16 / 8) / 4)
    assert m["rmse"] == pytest.approx(math.sqrt(16 / 4))
    assert m["rmse_log"] == pytest.approx(math.sqrt(math.log(1.5) ** 2 / 4))
    assert (m["a1"], m["a2"], m["a3"]) == pytest.approx((0.75, 1.0, 1.0))  # 1.5 < 1.25^2 = 1.5625


def test_median_scaling_removes_a_global_scale_and_reports_it():
    rng = np.random.default_rng(0)
    gt = rng.uniform(2, 60, (30, 40))
    m, ratio = eigen_image_metrics(gt / 7.0, gt, crop="none")
    assert ratio == pytest.approx(7.0)
    assert m["abs_rel"] == pytest.approx(0.0, abs=1e-12) and m["a1"] == 1.0
    unscaled, r1 = eigen_image_metrics(gt / 7.0, gt, crop="none", median_scaling=False)
    assert r1 == 1.0 and unscaled["abs_rel"] == pytest.approx(6 / 7)


def test_range_and_garg_crop_select_the_pixels():
    h, w = 375, 1242
    mask = garg_crop_mask(h, w)
    assert mask.sum() == (int(0.99189189 * h) - int(0.40810811 * h)) * (int(0.96405229 * w) - int(0.03594771 * w))
    assert not mask[0].any() and mask[300, 600]
    gt = np.full((h, w), 10.0)
    gt[:, :600] = 0.0       # no ground truth: ignored
    gt[:, 900:] = 200.0     # beyond 80 m: ignored
    pred = np.full((h, w), 10.0)
    pred[:100] = 1000.0     # outside the crop: ignored
    m, _ = eigen_image_metrics(pred, gt)
    assert m["abs_rel"] == pytest.approx(0.0)
    with pytest.raises(ValueError):
        eigen_image_metrics(pred, np.zeros((h, w)))


def test_prediction_is_resized_to_ground_truth_and_clamped():
    gt = np.full((20, 40), 50.0)
    m, _ = eigen_image_metrics(np.full((10, 20), 1e6), gt, crop="none", median_scaling=False)
    assert m["abs_rel"] == pytest.approx(30 / 50)  # clamped to 80 m


def test_accumulator_averages_per_image():
    acc = DepthMetricAccumulator(crop="none", median_scaling=False)
    gt = np.full((4, 4), 10.0)
    acc.add(np.full((4, 4), 10.0), gt)
    acc.add(np.full((4, 4), 12.0), gt)
    r = acc.result()
    assert r["abs_rel"] == pytest.approx(0.1) and r["images"] == 2


def test_intrinsics_error_and_table():
    err = intrinsics_error({"fx": 101.0, "fy": 99.0, "cx": 50.5, "cy": 24.0},
                           {"fx": 100.0, "fy": 100.0, "cx": 50.0, "cy": 25.0})
    assert err == pytest.approx({"fx_pct": 1.0, "fy_pct": -1.0, "cx_px": 0.5, "cy_px": -1.0})
    depth = {"all": {"abs_rel": 0.1, "sq_rel": 0.2, "rmse": 3.0, "rmse_log": 0.15, "a1": 0.9, "a2": 0.95,
                     "a3": 0.99, "images": 5}}
    intr = {"width": 100, "height": 50, "learned": {"fx": 101.0, "fy": 99.0, "cx": 50.5, "cy": 24.0},
            "truth": {"fx": 100.0, "fy": 100.0, "cx": 50.0, "cy": 25.0}, "error": err}
    text = format_table(depth, intr)
    row = next(line for line in text.splitlines() if line.startswith("all"))
    assert "0.1000" in row and "+1.00" in row and "-1.00" in row and "+0.50" in row


def test_evaluate_cli_writes_table_and_json(tmp_path, tiny_checkpoint):
    from conftest import run_cli

    out = tmp_path / "eval.json"
    r = run_cli("evaluate", str(tiny_checkpoint), "--motions", "turns", "--seeds", "1000", "--frames", "5",
                "--gt-width", "256", "--gt-height", "128", "--json", str(out))
    assert r.returncode == 0, r.stderr
    assert "AbsRel" in r.stdout and "fx %" in r.stdout
    result = json.loads(out.read_text())
    assert result["depth"]["all"]["images"] == 3
    tiny_abs_rel = result["depth"]["all"]["abs_rel"]
    # The bundled model on the same frames: its depth is real (measured AbsRel 0.054, d<1.25 0.952; MODEL.md has
    # 0.067 over 144 images), and the random tiny model must score clearly worse, so the metric sees the nets.
    bundled = tmp_path / "bundled.json"
    r = run_cli("evaluate", str(default_model_path()), "--motions", "turns", "--seeds", "1000", "--frames", "5",
                "--gt-width", "256", "--gt-height", "128", "--json", str(bundled))
    assert r.returncode == 0, r.stderr
    good = json.loads(bundled.read_text())["depth"]["all"]
    assert good["abs_rel"] < 0.1 and good["a1"] > 0.9, good
    assert tiny_abs_rel > 2 * good["abs_rel"], (tiny_abs_rel, good)
    # The tiny model was built with a nominal K 10 % above the truth at 128x64: the report must see that.
    assert result["intrinsics"]["error"]["fx_pct"] == pytest.approx(10.0, abs=0.5)
    assert result["intrinsics"]["width"] == 256


def test_evaluate_cli_missing_checkpoint_is_one_clear_line(tmp_path):
    from conftest import run_cli

    r = run_cli("evaluate", str(tmp_path / "nope.pt"))
    assert r.returncode == 2
    assert "checkpoint not found" in r.stderr and "Traceback" not in r.stderr

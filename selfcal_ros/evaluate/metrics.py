"""Eigen-protocol depth metrics (as reported by Monodepth2 and the source paper) and intrinsics error.

Protocol (DESIGN.md §1): ground truth valid in 1e-3..80 m, the Garg crop, per-image median scaling of the
prediction (monocular depth is up to scale), prediction clamped to the same range, then AbsRel, SqRel, RMSE,
RMSE log and the δ < 1.25^k accuracies, each averaged over images.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MIN_DEPTH = 1e-3
MAX_DEPTH = 80.0
# Garg et al.'s crop as fractions of the image: rows, then columns.
GARG_ROWS = (0.40810811, 0.99189189)
GARG_COLS = (0.03594771, 0.96405229)
METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


def garg_crop_mask(height: int, width: int) -> np.ndarray:
    """(H, W) bool: True inside the Garg crop (the region the velodyne covers in KITTI)."""
    mask = np.zeros((height, width), dtype=bool)
    r0, r1 = int(GARG_ROWS[0] * height), int(GARG_ROWS[1] * height)
    c0, c1 = int(GARG_COLS[0] * width), int(GARG_COLS[1] * width)
    mask[r0:r1, c0:c1] = True
    return mask


def depth_errors(gt: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    """The seven standard errors between two (N,) arrays of positive depths (no masking or scaling here)."""
    gt = gt.astype(np.float64)
    pred = pred.astype(np.float64)
    ratio = np.maximum(gt / pred, pred / gt)
    return {
        "abs_rel": float(np.mean(np.abs(gt - pred) / gt)),
        "sq_rel": float(np.mean((gt - pred) ** 2 / gt)),
        "rmse": float(np.sqrt(np.mean((gt - pred) ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(ratio < 1.25)),
        "a2": float(np.mean(ratio < 1.25 ** 2)),
        "a3": float(np.mean(ratio < 1.25 ** 3)),
    }


def resize_depth(pred: np.ndarray, height: int, width: int) -> np.ndarray:
    """(h, w) prediction -> (height, width) by bilinear interpolation (the protocol evaluates at GT resolution)."""
    if pred.shape == (height, width):
        return pred
    import cv2

    return cv2.resize(pred.astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR)


def eigen_image_metrics(pred: np.ndarray, gt: np.ndarray, crop: str = "garg", median_scaling: bool = True,
                        min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH) -> tuple[dict[str, float], float]:
    """Metrics of one image.

    pred: (h, w) predicted depth (resized to gt's size if needed); gt: (H, W) depth, 0 / NaN where unknown.
    Returns (metrics, median ratio applied to pred). Raises ValueError when no pixel is valid.
    """
    pred = resize_depth(pred, *gt.shape)
    valid = np.isfinite(gt) & (gt > min_depth) & (gt < max_depth)
    if crop == "garg":
        valid &= garg_crop_mask(*gt.shape)
    elif crop != "none":
        raise ValueError(f"unknown crop {crop!r} (garg or none)")
    if not valid.any():
        raise ValueError("no valid ground-truth depth inside the crop")
    g, p = gt[valid], pred[valid]
    ratio = float(np.median(g) / np.median(p)) if median_scaling else 1.0
    p = np.clip(p * ratio, min_depth, max_depth)
    return depth_errors(g, p), ratio


@dataclass
class DepthMetricAccumulator:
    """Averages per-image metrics over a test set, and keeps the spread of the median-scaling ratios."""
    crop: str = "garg"
    median_scaling: bool = True
    _rows: list[dict[str, float]] = field(default_factory=list)
    _ratios: list[float] = field(default_factory=list)

    def add(self, pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
        """pred (h, w) or (1, h, w), gt (H, W) -> this image's metrics."""
        metrics, ratio = eigen_image_metrics(np.squeeze(pred), np.squeeze(gt), self.crop, self.median_scaling)
        self._rows.append(metrics)
        self._ratios.append(ratio)
        return metrics

    @property
    def count(self) -> int:
        return len(self._rows)

    def result(self) -> dict[str, float]:
        """Mean of each metric, plus the median ratio's mean and relative std (scale consistency)."""
        if not self._rows:
            raise ValueError("no images were evaluated")
        out = {k: float(np.mean([r[k] for r in self._rows])) for k in METRIC_NAMES}
        ratios = np.asarray(self._ratios)
        out["scale_ratio_mean"] = float(ratios.mean())
        out["scale_ratio_rel_std"] = float(ratios.std() / ratios.mean())
        out["images"] = len(self._rows)
        return out


def intrinsics_error(estimate: dict[str, float], truth: dict[str, float]) -> dict[str, float]:
    """Signed K error of `estimate` vs `truth` ({"fx","fy","cx","cy"} at the same resolution):
    fx, fy in percent of the truth, cx, cy in pixels."""
    return {
        "fx_pct": 100.0 * (estimate["fx"] - truth["fx"]) / truth["fx"],
        "fy_pct": 100.0 * (estimate["fy"] - truth["fy"]) / truth["fy"],
        "cx_px": estimate["cx"] - truth["cx"],
        "cy_px": estimate["cy"] - truth["cy"],
    }

"""The learned path's loss as a function of the focal: where its minimum lies and how sharp it is. A probe.

Replays synthetic turns (60 frames, 640x192, 15 % wrong nominal, the default parameters of
launch_configs/synthetic.yaml) through `selfcal_ros.replay.replay`, keeps the calibrator, and then evaluates the
learned path's objective (`OnlineLearning.loss`: photometric + corners + pose pull) and its photometric part alone
on the training triplets, with the IntrinsicNet's fx = fy set to the truth x s for s over --scales and the pose
net as the replay left it. Writes the scan and the parabola-fit minimum of each.

    python bench/learned_scan.py [--seeds 0 1 5] [--out bench/results/history/FILE.json]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
from measure import run_pool, write_results  # noqa: E402
from synthetic_replay import replay_synthetic  # noqa: E402

SCALES = (0.94, 0.96, 0.98, 0.99, 1.0, 1.01, 1.02, 1.04, 1.06)


def _minimum(scales: list[float], losses: list[float]) -> float:
    """The focal at the minimum of the parabola through the lowest point and its two neighbours, % off the truth
    (NaN when that parabola opens downward)."""
    i = int(np.clip(np.argmin(losses), 1, len(losses) - 2))
    a, b, _ = np.polyfit(scales[i - 1:i + 2], losses[i - 1:i + 2], 2)
    return round(100 * ((-b / (2 * a)) - 1), 3) if a > 0 else float("nan")


def _case(seed: int) -> dict:
    import torch

    from selfcal_ros.core.cameras.pinhole import PinholeCamera
    from selfcal_ros.data.synthetic import generate

    torch.set_num_threads(1)
    made = []
    seq = generate("turns", 60, seed, 640, 192, nominal_error=0.15)
    r = replay_synthetic(seq, lambda cal: made.append(cal) or cal)
    cal = made[-1]
    learning, nets = cal.learning, cal.nets
    train = cal.buffer.train()
    K = seq.K
    h, w = seq.images.shape[1:3]
    end = nets.intrinsics.camera()
    total, photo = [], []
    for s in SCALES:
        nets.intrinsics.set_camera(PinholeCamera(w, h, s * K[0, 0], s * K[1, 1], K[0, 2], K[1, 2]))
        total.append(learning.loss(train))
        photo.append(learning.photometric(train))
    fx = r["truth"]["fx"]
    learned = [g["learned"]["fx"] for g in r["gate"] if g["learned"] is not None]
    return {"seed": seed, "triplets": len(train), "scales": list(SCALES),
            "objective": [round(v, 6) for v in total], "photometric": [round(v, 6) for v in photo],
            "objective_min_pct": _minimum(list(SCALES), total), "photometric_min_pct": _minimum(list(SCALES), photo),
            "learned_end_pct": round(100 * (end.scaled(w, h).fx / K[0, 0] - 1), 3),
            "learned_reported_pct": round(100 * (learned[-1] / fx - 1), 3) if learned else None,
            "geometric_pct": round(100 * (r["gate"][-1]["candidate"]["fx"] / fx - 1), 3)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 5])
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "history" / "learned_scan.json"))
    a = ap.parse_args()
    rows = run_pool(_case, a.seeds)
    write_results(a.out, "bench/learned_scan.py", rows=rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Which tracking errors move the window's focal: the pipeline's own track set, re-solved with its positions
swapped for the renderer's truth, in part or in whole, and with other robust settings (a diagnostic).

One synthetic sequence (default: bench_odometry_turn's stand-in of the held-back clip, clean) goes through a
WindowEstimator from the true K (rounds every 5 keyframes, so that the tracker's epipolar and outlier rejections
run as in a replay). Its final track set is then solved afresh (WindowBundle, 3 warm-started solves from 1.1 x f,
the true depth 1.3x too far for the scale) in these variants:
- tracked: the positions the tracker gave;
- exact: each track's birth pixel lifted with the rendered depth (only where it is smooth within 1 %) and projected
  through the true poses (tracks without a known birth depth are left out of every variant but `tracked`);
- small errors only / large errors only: exact, plus the tracker's error where it is below / at least --cut px;
- huber / outlier: the tracked positions with WindowConfig's huber_px or outlier_px changed.

    python bench/track_tail.py [--seed 33] [--realism] [--cut 0.3] [--out F]
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
import bench_odometry_turn as odo  # noqa: E402
from measure import results_header  # noqa: E402
from track_truth import birth_points, pipeline_tracks, true_pixels  # noqa: E402


def swapped(seq, tracker, points: dict[int, np.ndarray], keep_error=None):
    """A copy of the tracker with the known-birth tracks only, at their true positions plus the tracker's error
    where keep_error(|error| (N,)) is True."""
    from selfcal_ros.core.calib.tracks import FrameTracks

    out = copy.deepcopy(tracker)
    out.frames = []
    for f in tracker.frames:
        keep = np.array([t in points for t in f.ids.tolist()], bool)
        ids, seen = f.ids[keep], f.pts[keep].astype(np.float64)
        pts = true_pixels(seq, f.kf, np.array([points[t] for t in ids.tolist()]).reshape(-1, 3))
        if keep_error is not None:
            sel = keep_error(np.linalg.norm(seen - pts, axis=1))
            pts[sel] = seen[sel]
        out.frames.append(FrameTracks(f.kf, f.stamp, ids, pts.astype(np.float32)))
    return out


def solve(seq, tracker, **config) -> dict:
    """3 warm-started WindowBundle solves from 1.1 x f -> the final error, rms, sigma and landmarks."""
    from selfcal_ros.core.calib.window_ba import WindowBundle, WindowConfig
    from selfcal_ros.core.cameras.pinhole import PinholeCamera

    K, W, H = seq.K, seq.width, seq.height
    h, w = seq.depth.shape[1:]

    def depth_at(kf: int, pts: np.ndarray) -> np.ndarray:
        u = np.clip(np.round(pts[:, 0]).astype(int), 0, w - 1)
        v = np.clip(np.round(pts[:, 1]).astype(int), 0, h - 1)
        return 1.3 * seq.depth[kf][v, u]

    tracker = copy.deepcopy(tracker)               # a solve rejects tracks: each variant starts from the same set
    ba = WindowBundle(PinholeCamera(W, H, 1.1 * K[0, 0], 1.1 * K[1, 1], K[0, 2], K[1, 2]), WindowConfig(**config))
    for _ in range(3):
        r = ba.solve(tracker, depth_at, {f.kf for f in tracker.frames})
    c = r.camera
    return {"ok": r.ok, "fx_pct": round(100 * (c.fx / K[0, 0] - 1), 3), "cx_px": round(c.cx - K[0, 2], 2),
            "cy_px": round(c.cy - K[1, 2], 2), "rms_px": round(r.rms_px, 3),
            "sigma_fx_pct": round(100 * r.sigma["fx"] / c.fx, 3), "landmarks": r.landmarks}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=33)
    ap.add_argument("--realism", action="store_true", help="with bench_odometry_turn's movers, noise and exposure")
    ap.add_argument("--cut", type=float, default=0.3, help="px: the split between small and large tracking errors")
    ap.add_argument("--out", default=None, help="append the result as a JSON line to this file")
    a = ap.parse_args()
    from selfcal_ros.data.synthetic import generate

    seq = generate("corner", 51, a.seed, *odo.SIZE, **odo.K_ODOMETRY, **(odo.REALISM if a.realism else {}))
    tracker = pipeline_tracks(seq, 5)
    points = birth_points(seq, tracker)
    rows = {"tracked": solve(seq, tracker), "exact": solve(seq, swapped(seq, tracker, points)),
            f"exact + errors < {a.cut} px": solve(seq, swapped(seq, tracker, points, lambda e: e < a.cut)),
            f"exact + errors >= {a.cut} px": solve(seq, swapped(seq, tracker, points, lambda e: e >= a.cut))}
    for name, config in (("huber_px 0.5", {"huber_px": 0.5}), ("huber_px 0.3", {"huber_px": 0.3}),
                         ("outlier_px 1.5", {"outlier_px": 1.5}), ("outlier_px 1.0", {"outlier_px": 1.0}),
                         ("huber_px 0.5, outlier_px 1.5", {"huber_px": 0.5, "outlier_px": 1.5})):
        rows[f"tracked, {name}"] = solve(seq, tracker, **config)
    for name, r in rows.items():
        print(f"{name:32s} {json.dumps(r)}", flush=True)
    if a.out:
        with open(a.out, "a") as f:
            f.write(json.dumps({**results_header("bench/track_tail.py"), "known_birth_tracks": len(points),
                                "variants": rows}) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

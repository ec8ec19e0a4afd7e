"""Per-pair KLT error of the window tracker's settings against the renderer's true correspondences.

Corners of frame i (integer pixels, so the true depth lookup is exact) are tracked into frame i+1 with the
tracker's LK parameters on normalised grey images, and compared with their true projection (depth, poses, K of
the synthetic sequence). Prints the median |error|, the median error along the true flow (a lag or lead would be
a scale-like bias) and the mean (x, y) error of the inliers (|error| < 1 px).

    python bench/klt_error.py [--motion corner] [--W 1242] [--H 375] [--pairs 10]
"""
from __future__ import annotations

import argparse

import cv2
import numpy as np

from selfcal_ros.core.calib.tracks import TrackerConfig, lk_params, normalise_grey
from selfcal_ros.core.cameras.distorted import LensDistortion
from selfcal_ros.data.synthetic import generate


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--motion", default="corner")
    ap.add_argument("--W", type=int, default=1242)
    ap.add_argument("--H", type=int, default=375)
    ap.add_argument("--pairs", type=int, default=10)
    ap.add_argument("--lens", default=None, metavar="K1,K2", help="frames through a plumb_bob lens")
    a = ap.parse_args()
    lens = LensDistortion("plumb_bob", (*map(float, a.lens.split(",")), 0.0, 0.0, 0.0)) if a.lens else None
    seq = generate(a.motion, a.pairs + 1, 0, a.W, a.H, distortion=lens)
    K, Ki = seq.K, np.linalg.inv(seq.K)
    errs, flows, starts = [], [], []
    for i in range(a.pairs):
        g0, g1 = (normalise_grey(cv2.cvtColor(seq.images[j], cv2.COLOR_RGB2GRAY)) for j in (i, i + 1))
        p = np.round(cv2.goodFeaturesToTrack(g0, 600, 0.005, 12, blockSize=7).reshape(-1, 2)).astype(np.float32)
        q, st, _ = cv2.calcOpticalFlowPyrLK(g0, g1, p.reshape(-1, 1, 2), None, **lk_params(TrackerConfig(), a.W))
        d = seq.depth[i][p[:, 1].astype(int), p[:, 0].astype(int)]
        und = p if lens is None else lens.undistort(p, K)
        X = np.linalg.inv(seq.poses[i + 1]) @ seq.poses[i] @ np.r_[(Ki @ np.c_[und, np.ones(len(p))].T) * d,
                                                                   np.ones((1, len(p)))]
        if lens is None:
            t = (K @ X[:3]).T
            t = t[:, :2] / t[:, 2:3]
        else:
            t = lens.project(X[:3].T, K)
        ok = st.reshape(-1) == 1
        starts.append(p[ok])
        errs.append(q.reshape(-1, 2)[ok] - t[ok])
        flows.append(t[ok] - p[ok])
    e, f = np.concatenate(errs), np.concatenate(flows)
    n = np.linalg.norm(e, axis=1)
    inl = n < 1.0
    along = (e[inl] * f[inl]).sum(1) / np.maximum(np.linalg.norm(f[inl], axis=1), 1e-9)
    flow = float(np.median(np.linalg.norm(f, axis=1)))
    print(f"{len(n)} tracks: median |error| {np.median(n):.3f} px, median flow {flow:.1f} px, "
          f"median error along the flow {np.median(along):+.4f} px, inlier mean (x, y) {e[inl].mean(0).round(4)}")
    # error along the radius from the image centre (a lens' radial term would show here), by radius
    off = np.concatenate(starts)[inl] - np.array([K[0, 2], K[1, 2]])
    rad = np.linalg.norm(off, axis=1)
    radial = (e[inl] * off).sum(1) / np.maximum(rad, 1e-9)
    for lo, hi in ((0, 0.25), (0.25, 0.5), (0.5, 0.75), (0.75, 1.01)):
        sel = (rad >= lo * rad.max()) & (rad < hi * rad.max())
        print(f"  radius {lo:.2f}-{hi:.2f} of max: {sel.sum()} tracks, mean radial error {radial[sel].mean():+.4f} px")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

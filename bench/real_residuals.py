"""The window's residuals by template NCC, at the true K, monitoring off (a diagnostic; bench/NOTES.md "Session 28").

The window tracker runs with its feature monitoring off over the shared real KITTI 78 frames (or an odometry
stand-in with movers, noise and exposure), solving from the true K held (rounds every 6 keyframes). After the
rounds at keyframes 41, 59 and 77, each refined observation of a landmark gets its reprojection residual in that
solve; printed: the median residual per NCC band. Only the medians are meant: the pooled observations include
those the solve left out as outliers, so the tail shares are not the solve's.

    python bench/real_residuals.py kitti
    python bench/real_residuals.py standin 34
"""
import glob
import sys

import cv2
import numpy as np
import torch

import track_truth as tt
from window_probe import KITTI
from selfcal_ros.core.calib.window_estimator import WindowEstimator
from selfcal_ros.core.calib.tracks import TrackerConfig, WindowTracker
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.keyframes import Keyframe
ncc = tt.record_ncc()
mode = sys.argv[1]
if mode == 'kitti':
    files = sorted(glob.glob(str(KITTI / '2011_09_26' / '*' / 'image_02' / 'data' / '*.png')))[:78]
    images = [cv2.cvtColor(cv2.imread(f), cv2.COLOR_BGR2RGB) for f in files]
    truth = PinholeCamera(1242, 375, 721.5377, 721.5377, 609.5593, 172.8540)
else:
    from bench_odometry_turn import K_ODOMETRY, SIZE, REALISM
    from selfcal_ros.data.synthetic import generate
    seq = generate('corner', 51, int(sys.argv[2]), *SIZE, **K_ODOMETRY, **REALISM)
    images, K = seq.images, seq.K
    truth = PinholeCamera(SIZE[0], SIZE[1], K[0, 0], K[1, 1], K[0, 2], K[1, 2])
est = WindowEstimator(); est.tracker = WindowTracker(TrackerConfig(min_template_ncc=0.0, max_misalignment_px=0.0), est.window)


def depth(x: torch.Tensor) -> torch.Tensor:
    return torch.full((len(x), 1, x.shape[2], x.shape[3]), 15.0)


res_all = []
def collect() -> None:
    """Pool the residuals of this round's refined landmark observations."""
    b = est.bundle; Kb = b.camera.K
    for f in est.tracker.frames:
        if f.kf not in b.poses: continue
        T = b.poses[f.kf]
        for tid, p in zip(f.ids.tolist(), f.pts):
            if tid not in b.points or tid in est.tracker.rejected: continue
            pc = T[:3, :3].T @ (b.points[tid] - T[:3, 3])
            if pc[2] <= 0: continue
            q = Kb @ pc; q = q[:2] / q[2]
            n = ncc.get((tid, f.kf))
            if n is not None: res_all.append((f.kf, tid, float(np.linalg.norm(q - p)), n))
for i, im in enumerate(images):
    net = torch.from_numpy(cv2.resize(im, (320, 96))).permute(2, 0, 1).float() / 255
    est.push(Keyframe(i, 0.1 * i, net, grey=cv2.cvtColor(im, cv2.COLOR_RGB2GRAY)))
    if i >= 4 and i % 6 == 5 or i == len(images) - 1:
        est.run_round(truth, depth, ())
        if i in (41, 59, 77) or i == len(images) - 1: collect()
r = np.array([x[2] for x in res_all]); n = np.array([x[3] for x in res_all])
print(mode, sys.argv[2:] , 'refined observations on landmarks (3 windows pooled)', len(r), 'median residual', round(float(np.median(r)), 3))
for lo, hi in ((0, .9), (.9, .95), (.95, .97), (.97, .98), (.98, .99), (.99, 1.01)):
    b = (n >= lo) & (n < hi)
    if b.any(): print(f'NCC {lo:.2f}-{hi:.2f}: n {b.sum():5d} ({b.mean():.3f}), median residual {np.median(r[b]):.3f} px')

"""The window estimator alone, round by round, on one synthetic sequence (or the shared KITTI frames): the probe
behind the session-6 tables in bench/NOTES.md ("calibration steps", cy over a corner).

No calibrator, no gate, no depth net: keyframes go straight into a WindowEstimator, the depth is a constant 15 m
(it only sets the first pair's scale), and each round prints the candidate's error against the truth, its
inflated 1-sigma, the landmarks, which parameters the evidence observes, the window rotation, and the held-out
cost of the candidate, of the start and of the truth. The start is never updated (there is no gate).

    python bench/window_probe.py --motion corner --N 51 --seed 0 --W 1242 --H 375 --start 1.1 --dcx 12 --dcy -5
"""
from __future__ import annotations

import argparse
import glob
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from selfcal_ros.core.calib.tracks import TrackerConfig, WindowTracker
from selfcal_ros.core.calib.window_ba import WindowConfig
from selfcal_ros.core.calib.window_estimator import NoEvidence, WindowEstimator
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.cameras.distorted import DistortedPinhole, LensDistortion
from selfcal_ros.core.keyframes import Keyframe
from selfcal_ros.data.synthetic import generate

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_raw_2011_09_26_sfnd78"


def _mask_black(px: int) -> None:
    """WindowTracker.add with a mask of the non-black pixels, eroded by `px`, when it is given none."""
    add = WindowTracker.add
    kernel = np.ones((2 * px + 1, 2 * px + 1), np.uint8)

    def masked(self, kf, stamp, grey, mask=None):
        if mask is None:
            mask = cv2.erode((grey > 0).astype(np.uint8), kernel)
        return add(self, kf, stamp, grey, mask)

    WindowTracker.add = masked


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--motion", default="turns")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--W", type=int, default=640)
    ap.add_argument("--H", type=int, default=192)
    ap.add_argument("--N", type=int, default=60, help="frames (every one a keyframe)")
    ap.add_argument("--start", type=float, default=1.15, help="start focal / true focal")
    ap.add_argument("--dcx", type=float, default=0.0)
    ap.add_argument("--dcy", type=float, default=0.0)
    ap.add_argument("--every", type=int, default=3, help="a round every this many keyframes")
    ap.add_argument("--track-age", type=int, default=8, help="TrackerConfig.max_track_age (where not refined)")
    ap.add_argument("--affine-age", type=int, default=12, help="TrackerConfig.affine_track_age")
    ap.add_argument("--no-affine", action="store_true", help="LK alone (TrackerConfig.affine_min_side 0)")
    ap.add_argument("--affine-min-side", type=int, default=TrackerConfig.affine_min_side,
                    help="TrackerConfig.affine_min_side: the smallest LK window that is refined (11 at 640 px)")
    ap.add_argument("--corners", type=int, default=600, help="TrackerConfig.max_corners")
    ap.add_argument("--fb-px", type=float, default=TrackerConfig.fb_px, help="TrackerConfig.fb_px")
    ap.add_argument("--min-ncc", type=float, default=TrackerConfig.min_template_ncc,
                    help="TrackerConfig.min_template_ncc")
    ap.add_argument("--max-misalign", type=float, default=TrackerConfig.max_misalignment_px,
                    help="TrackerConfig.max_misalignment_px (0: the NCC floor alone)")
    ap.add_argument("--monitor", default=None, metavar="RULE",
                    help="a feature-monitoring rule of bench/monitor_rules.py instead of --min-ncc's floor")
    ap.add_argument("--huber-px", type=float, default=WindowConfig.huber_px, help="WindowConfig.huber_px")
    ap.add_argument("--outlier-px", type=float, default=WindowConfig.outlier_px, help="WindowConfig.outlier_px")
    ap.add_argument("--two-pass", type=float, default=None, metavar="CUT",
                    help="a second solve each round without the tracks above CUT px (bench/two_pass.py)")
    ap.add_argument("--kitti", action="store_true", help="the shared real KITTI frames instead (truth P_rect_02)")
    ap.add_argument("--kitti-width", type=int, default=None, metavar="W",
                    help="with --kitti: the frames resized to this width (640: the 640 px tracking path on real pixels)")
    ap.add_argument("--kitti-rotated", type=float, default=None, metavar="YAW",
                    help="the shared real KITTI frames through a +-YAW deg turn (bench_kitti_rotated.py)")
    ap.add_argument("--rotate", type=float, default=None, metavar="YAW",
                    help="synthetic frames through the same +-YAW deg turn as --kitti-rotated")
    ap.add_argument("--no-crop", action="store_true", help="with --kitti-rotated: keep the black border")
    ap.add_argument("--black-mask", type=int, default=None, metavar="PX",
                    help="probe: new corners only where the frame is not black, PX px inside (WindowTracker.add "
                         "given that mask; the package passes none for a pinhole)")
    ap.add_argument("--lens", default=None, metavar="K1,K2[,P1,P2,K3]",
                    help="synthetic frames through a plumb_bob lens")
    ap.add_argument("--fx-ratio", type=float, default=None, metavar="R",
                    help="synthetic: true focal R x width (KITTI raw's 0.69 keeps its k3 lens unfolded)")
    ap.add_argument("--movers", type=int, default=0, help="synthetic: independently moving vehicles")
    ap.add_argument("--noise", type=float, default=0.0, help="synthetic: sensor noise, grey levels")
    ap.add_argument("--exposure", type=float, default=0.0, help="synthetic: exposure changes, relative")
    ap.add_argument("--refine", type=float, default=None, metavar="SCALE",
                    help="with --lens: refine k1, k2 from SCALE x the true ones (else D is held at the truth)")
    ap.add_argument("--odometry-standin", action="store_true",
                    help="bench_odometry_turn's stand-in instead (a corner, 51 frames, 1241x376, odometry K)")
    ap.add_argument("--aligned-mips", action="store_true",
                    help="synthetic: render with the mip levels centred on each other (track_truth.aligned_mips)")
    ap.add_argument("--hold-k", action="store_true",
                    help="hold K at the start (nothing free): does the trajectory itself hold together?")
    a = ap.parse_args()
    if a.black_mask is not None:
        _mask_black(a.black_mask)
    if a.aligned_mips:
        from track_truth import aligned_mips

        aligned_mips()
    d = [float(x) for x in a.lens.split(",")] if a.lens else []
    lens = LensDistortion("plumb_bob", tuple(d + [0.0] * (5 - len(d)))) if a.lens else None
    if a.kitti_rotated is not None:
        from bench_kitti_rotated import rotated_frames

        images, K, _ = rotated_frames(a.N, a.kitti_rotated, crop=not a.no_crop)
        H, W = images[0].shape[:2]
        truth = PinholeCamera(W, H, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    elif a.kitti:
        files = sorted(glob.glob(str(KITTI / "2011_09_26" / "*" / "image_02" / "data" / "*.png")))[:a.N]
        images = [cv2.cvtColor(cv2.imread(f), cv2.COLOR_BGR2RGB) for f in files]
        H, W = images[0].shape[:2]
        truth = PinholeCamera(W, H, 721.5377, 721.5377, 609.5593, 172.8540)
        if a.kitti_width:
            W, H = a.kitti_width, round(H * a.kitti_width / W)
            images = [cv2.resize(im, (W, H), interpolation=cv2.INTER_AREA) for im in images]
            truth = truth.scaled(W, H)
    else:
        f = {} if a.fx_ratio is None else {"fx": a.fx_ratio * a.W, "fy": a.fx_ratio * a.W}
        motion, N, W, H = a.motion, a.N, a.W, a.H
        if a.odometry_standin:
            from bench_odometry_turn import K_ODOMETRY, SIZE

            motion, N, (W, H), f = "corner", 51, SIZE, dict(K_ODOMETRY)
        seq = generate(motion, N, a.seed, W, H, distortion=lens, movers=a.movers, noise=a.noise,
                       exposure=a.exposure, **f)
        images, K = seq.images, seq.K
        if a.rotate is not None:
            from bench_kitti_rotated import rotate_frames

            images, K, _ = rotate_frames(list(images), K, a.rotate)
            H, W = images[0].shape[:2]
        truth = PinholeCamera(W, H, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    if a.monitor:
        from monitor_rules import install

        install(a.monitor, a.affine_min_side)
    if a.two_pass is not None:
        import two_pass

        two_pass.install(a.two_pass)
    start = PinholeCamera(W, H, truth.fx * a.start, truth.fy * a.start, truth.cx + a.dcx, truth.cy + a.dcy)
    est = WindowEstimator(distortion=lens, refine_distortion=a.refine is not None,
                          config=WindowConfig(huber_px=a.huber_px, outlier_px=a.outlier_px))
    if a.refine is not None:
        start = DistortedPinhole.of(start, lens.with_radial(a.refine * lens.coeffs[0], a.refine * lens.coeffs[1]))
    tracking = TrackerConfig(max_track_age=a.track_age, max_corners=a.corners, affine_track_age=a.affine_age,
                             affine_min_side=0 if a.no_affine else a.affine_min_side, fb_px=a.fb_px,
                             min_template_ncc=a.min_ncc, max_misalignment_px=a.max_misalign)
    est.tracker = WindowTracker(tracking, est.window)

    def depth(x: torch.Tensor) -> torch.Tensor:
        return torch.full((len(x), 1, x.shape[2], x.shape[3]), 15.0)

    t0 = time.time()
    for i, im in enumerate(images):
        net = torch.from_numpy(cv2.resize(im, (320, 96))).permute(2, 0, 1).float() / 255
        est.push(Keyframe(i, 0.1 * i, net, grey=cv2.cvtColor(im, cv2.COLOR_RGB2GRAY)))
        if not ((i >= 4 and i % a.every == a.every - 1) or i == len(images) - 1):
            continue
        ev = est.run_round(start, depth, ()) if a.hold_k else est.run_round(start, depth)
        if isinstance(ev, NoEvidence):
            print(i, ev.reason)
            continue
        c, r, s = ev.candidate, ev.result, ev.sigma_px
        print(f"kf {i} {ev.ms_per_keyframe:.0f}ms/kf fx {100 * (c.fx / truth.fx - 1):+.2f}% "
              f"cx {c.cx - truth.cx:+.2f} cy {c.cy - truth.cy:+.2f} sig {100 * s['fx'] / c.fx:.2f}% "
              f"{s['cx']:.2f} {s['cy']:.2f} lm {r.landmarks} n {r.observations} kfs {r.keyframes} "
              f"rms {r.rms_px:.2f} var {r.variance_factor:.2f} "
              f"obs {''.join(k for k, v in ev.observed.items() if v)} "
              f"exc y{ev.excitation['yaw']:.1f}/p{ev.excitation['pitch']:.1f} "
              + (f"k1 {c.lens.coeffs[0] - lens.coeffs[0]:+.4f} k2 {c.lens.coeffs[1] - lens.coeffs[1]:+.4f} "
                 f"sig {s['k1']:.2f}px " if a.refine is not None else "") +
              f"AB c {est.held_out_cost(c):.4f} p {est.held_out_cost(start):.4f} t {est.held_out_cost(truth):.4f}",
              flush=True)
    print(f"total {time.time() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The fast turn of test_window_placement.py, round by round: the window estimator alone on the first N frames of
a synthetic corner (seed 6, 1242x375, 3 movers, 2 grey levels of noise, +-20 % exposure) from fx +10 %, cx
-12.2 px, a round every 6 keyframes. Prints each round's fx error, cx error, 1-sigma (image px), which parameters
the evidence calls observed, and the solve's variance factor (bench/NOTES.md "Session 31": the last round ran to
fx +19.6 % on one machine and +2.3 % on another; "Session 32": with a poor warm fit solved again from scratch,
+1.6 %).

    python bench/fast_turn_probe.py [--frames 24]

test_window_placement.py's fast-turn test runs `fast_turn()`.
"""
from __future__ import annotations

import argparse
from typing import Callable

import cv2
import torch

from selfcal_ros.core.calib.window_estimator import Evidence, NoEvidence, WindowEstimator
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.keyframes import Keyframe
from selfcal_ros.data.synthetic import generate


def window_rounds(images, start: PinholeCamera, round_after: Callable[[int], bool]) -> list[Evidence | NoEvidence]:
    """The window estimator alone over `images` (N, H, W, 3) uint8 from `start`, a round after each keyframe i
    where round_after(i), the depth a constant 15 m (it sets the scale only) -> each round's outcome."""
    est = WindowEstimator()
    depth = lambda x: torch.full((len(x), 1, x.shape[2], x.shape[3]), 15.0)    # noqa: E731
    rounds = []
    for i, im in enumerate(images):
        net = torch.from_numpy(cv2.resize(im, (320, 96))).permute(2, 0, 1).float() / 255
        est.push(Keyframe(i, 0.1 * i, net, grey=cv2.cvtColor(im, cv2.COLOR_RGB2GRAY)))
        if round_after(i):
            rounds.append(est.run_round(start, depth))
    return rounds


def fast_turn(frames: int = 24) -> tuple[PinholeCamera, PinholeCamera, list[Evidence | NoEvidence]]:
    """-> (the truth, the start, each round's outcome) of the window estimator on the clip (see the docstring)."""
    seq = generate("corner", frames, 6, 1242, 375, movers=3, noise=2.0, exposure=0.2)
    K = seq.K
    truth = PinholeCamera(1242, 375, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    start = PinholeCamera(1242, 375, 1.1 * truth.fx, 1.1 * truth.fy, truth.cx - 12.2, truth.cy + 3.46)
    return truth, start, window_rounds(seq.images, start, lambda i: i % 6 == 5)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24, help="the clip's length (the corner's turn spans it)")
    truth, _, rounds = fast_turn(ap.parse_args().frames)
    for i, out in zip(range(5, 10**6, 6), rounds):
        if not isinstance(out, Evidence):
            print(f"frame {i}: no evidence: {out.reason}")
            continue
        c, s = out.candidate, out.sigma_px
        print(f"frame {i}: fx {100 * (c.fx / truth.fx - 1):+.2f} %  cx {c.cx - truth.cx:+.2f} px  sigma fx "
              f"{100 * s['fx'] / c.fx:.2f} % cx {s['cx']:.2f} px  observed "
              f"{','.join(k for k, v in out.observed.items() if v) or '-'}  variance {out.result.variance_factor:.3f}"
              f"  landmarks {out.result.landmarks}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

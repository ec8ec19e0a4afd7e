"""`selfcal demo`: the README's main job on the embedded default model.

Synthesises a `turns` bag whose nominal K is 15 % wrong, starts the `recalibrator` node in its own process, plays
the bag into it with `selfcal play`, listens to /camera/camera_info_calibrated and prints the calibrated K, the
truth and the error.
"""
from __future__ import annotations

import argparse

# The node's defaults. The synthetic nominal error scales fx and fy alike (data/camerainfo.perturb_K keeps the
# pixel aspect), so the default aspect tie holds. Untied (as this demo once ran), fy needs 5 deg of pitch in the
# window, which `turns` does not carry: fy stayed at the nominal's +15 % while fx came to +0.93 %.
DEMO_PARAMS = {"device": "auto"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the main job on the embedded default: live recalibration of a synthetic "
                       "bag with a 15 %% wrong nominal K")
    p.add_argument("--out", default="demo_out", help="working folder (bag, calibration file, report; default demo_out)")
    p.add_argument("--frames", type=int, default=80, help="frames in the synthetic bag at 10 Hz (default 80)")
    p.add_argument("--seed", type=int, default=0, help="synthetic scene / motion seed (default 0)")
    p.add_argument("--nominal-error", type=float, default=0.15, help="relative error of the nominal K (default 0.15)")
    p.add_argument("--idle-rounds", type=int, default=30,
                   help="rounds the node keeps refining after the bag ends (default 30)")
    p.add_argument("--timeout", type=float, default=240.0, help="give up after this many seconds (default 240)")
    p.add_argument("--model", default="", help="checkpoint (default: the bundled model)")
    p.add_argument("--json", metavar="FILE", help="also write the result as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from selfcal_ros.demo_live import run_live_demo

    out = Path(args.out)
    result = run_live_demo(out, frames=args.frames, seed=args.seed, nominal_error=args.nominal_error,
                           idle_rounds=args.idle_rounds, timeout=args.timeout, model=args.model,
                           params=DEMO_PARAMS, log=print)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0

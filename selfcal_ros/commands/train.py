"""`selfcal train`: offline self-supervised training (Monodepth2 x IntrinsicNet), one process or torchrun/DDP."""
from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train depth, pose and intrinsics from video (no labels)",
                       description="Self-supervised training. Under torchrun the same command runs DDP "
                                   "(gloo on CPU, nccl on CUDA); rank 0 alone writes checkpoints and logs.")
    d = p.add_argument_group("data")
    d.add_argument("--data", default="synthetic",
                   help="synthetic, kitti or bag, or a comma list of them trained together (one K for all: their "
                   "cameras must agree), e.g. synthetic,kitti")
    d.add_argument("--real-repeat", type=int, default=1, metavar="N",
                   help="with a comma list: each kitti / bag triplet N times per epoch (a few real frames among "
                   "many synthetic ones)")
    d.add_argument("--kitti-root", help="KITTI raw root (holds 2011_09_26/... folders)")
    d.add_argument("--split", default="eigen_zhou",
                   help="split file of 'folder frame side' lines, or a shipped split name (eigen_zhou)")
    d.add_argument("--bags", nargs="+", help="ROS 2 bags of one camera (/camera/image_raw [+ camera_info])")
    d.add_argument("--max-gap", type=float, default=0.5, help="bags: largest time gap inside a triplet (s)")
    d.add_argument("--motions", default="turns,mixed", help="synthetic: comma-separated motions")
    d.add_argument("--seeds", default="0-7", help="synthetic: sequence seeds, e.g. 0-19,40")
    d.add_argument("--frames", type=int, default=40, help="synthetic: frames per sequence")
    d.add_argument("--nominal-error", type=float, default=0.0, help="synthetic: error of the claimed K")
    d.add_argument("--pitch-roll", type=float, default=0.3, help="synthetic: pitch/roll amplitude (deg/frame)")
    m = p.add_argument_group("model")
    m.add_argument("--encoder", type=int, choices=(18, 34, 50), default=None,
                   help="ResNet depth (default 18, or the --init/--resume checkpoint's)")
    m.add_argument("--encoder-width", type=float, default=None, help="ResNet channel multiplier (light models)")
    m.add_argument("--encoder-weights", help="torchvision ImageNet state_dict file for both encoders")
    m.add_argument("--width", type=int, default=None, help="network width (default 640, or the checkpoint's)")
    m.add_argument("--height", type=int, default=None, help="network height (default 192, or the checkpoint's)")
    m.add_argument("--scales", default=None, help="loss scales, e.g. 0,1,2,3 (default) or 0 (cheaper)")
    m.add_argument("--camera-model", default=None, help="camera model (default pinhole, or the checkpoint's)")
    m.add_argument("--fixed-intrinsics", action="store_true", help="keep K at the nominal, learn depth + pose only")
    m.add_argument("--no-aspect-tie", action="store_true", help="learn fy freely (needs pitch to be observable)")
    m.add_argument("--nominal", help="initial K as fx,fy,cx,cy[,width,height] (default: from the data)")
    m.add_argument("--init", help="start from this model checkpoint's weights (fine-tuning)")
    m.add_argument("--freeze", default="", help="comma list of nets to hold fixed: depth, pose")
    m.add_argument("--gt-depth", action="store_true", help="synthetic: hold depth at the true depth (rescaled to the depth net's scale)")
    m.add_argument("--gt-pose", action="store_true",
                   help="synthetic, with --gt-depth: hold the relative poses at the truth (K-only learning)")
    m.add_argument("--depth-supervision", type=float, default=0.0,
                   help="synthetic: weight of a scale-free loss against the true depth (0: self-supervised only); "
                   "with a comma list of --data, on the synthetic triplets only")
    o = p.add_argument_group("optimisation")
    g = o.add_mutually_exclusive_group()
    g.add_argument("--steps", type=int, help="optimiser steps")
    g.add_argument("--epochs", type=int, help="passes over the data (default 20 when --steps is not given)")
    o.add_argument("--batch", type=int, default=4)
    o.add_argument("--lr", type=float, default=1e-4)
    o.add_argument("--lr-intrinsics", type=float, default=1e-2)
    o.add_argument("--intrinsics-warmup", type=int, default=0,
                   help="hold K for the first N steps (while depth and pose are still random)")
    o.add_argument("--bundle-every", type=int, default=0,
                   help="every N steps (and at the last) set K from the node's window bundle adjustment over the "
                        "longest clip, the parameters it observes, when its focal 1-sigma is under 5 %% (0: off; the "
                        "photometric loss alone)")
    o.add_argument("--lr-step", type=int, default=15, help="StepLR: epochs between 10x decays")
    o.add_argument("--flip", choices=("auto", "on", "off"), default="auto",
                   help="horizontal flip; auto: only with fixed intrinsics and a central cx (a flip moves cx)")
    o.add_argument("--no-augment", action="store_true", help="no colour jitter and no flip")
    o.add_argument("--seed", type=int, default=0)
    r = p.add_argument_group("run")
    r.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    r.add_argument("--amp", action="store_true", help="mixed precision (CUDA only; ignored with a warning on CPU)")
    r.add_argument("--num-workers", type=int, default=0)
    r.add_argument("--resume", help="training checkpoint (out/last.pt) to continue from")
    r.add_argument("--max-minutes", type=float, default=0.0,
                   help="stop and save after this much wall time even if --steps are not done (0: no limit)")
    r.add_argument("--checkpoint-every", type=int, default=0, help="also checkpoint every N steps")
    r.add_argument("--out", default="runs/train", help="output folder")
    r.add_argument("--half", action="store_true", help="store the final model.pt in fp16")
    r.add_argument("--tensorboard", action="store_true", help="write TensorBoard logs to OUT/tensorboard")
    r.add_argument("--no-progress", action="store_true")
    r.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json

    import torch

    from selfcal_ros.errors import UserError
    from selfcal_ros.train.ddp import first_error_across_ranks, init_distributed, shutdown
    from selfcal_ros.train.loop import Trainer
    from selfcal_ros.train.setup import build

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.steps is None and args.epochs is None:
        args.epochs = 20
    ctx = init_distributed(args.device)
    try:
        error, built = None, None
        try:
            built = build(args, ctx)
        except UserError as e:
            error = str(e)
        error = first_error_across_ranks(error, ctx)  # all ranks stop together: no rank left waiting
        if error:
            raise UserError(error)
        model, dataset, cfg, resume, out = built
        result = Trainer(model, dataset, cfg, ctx, out, resume).fit()
        if ctx.is_main:
            summary = {"command": cfg.run["command"], "steps": result.steps, "wall_s": round(result.wall_s, 2),
                       "losses": result.losses, "camera": result.camera, "world_size": ctx.world_size,
                       "model": str(result.model_path), "history": result.history}
            (out / "train.json").write_text(json.dumps(summary, indent=1))
            cam = result.camera
            print(f"trained {result.steps} steps in {result.wall_s:.1f} s; loss {result.losses.get('loss', 0):.4f}; "
                  f"K fx={cam['fx']:.2f} fy={cam['fy']:.2f} cx={cam['cx']:.2f} cy={cam['cy']:.2f}; "
                  f"model {result.model_path}")
    finally:
        shutdown(ctx)
    return 0

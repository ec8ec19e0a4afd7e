"""`selfcal evaluate`: Eigen depth metrics and the learned K vs the true K, as one table (text + JSON)."""
from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="depth metrics (Eigen protocol) and K error of a checkpoint")
    p.add_argument("checkpoint", nargs="?", help="model checkpoint (default: the bundled model)")
    p.add_argument("--data", choices=("synthetic", "kitti", "bag", "landmarks"), default="synthetic",
                   help="landmarks: real frames of one KITTI drive (--drive) against the window bundle's "
                   "triangulated landmarks, K held at the drive's calibration")
    p.add_argument("--motions", default="turns,mixed", help="synthetic: motions")
    p.add_argument("--seeds", default="1000-1003", help="synthetic: held-back seeds (training used low ones)")
    p.add_argument("--frames", type=int, default=40, help="synthetic: frames per sequence")
    p.add_argument("--gt-width", type=int, default=640, help="synthetic: rendered (ground-truth) width")
    p.add_argument("--gt-height", type=int, default=192, help="synthetic: rendered (ground-truth) height")
    p.add_argument("--kitti-root", help="KITTI raw root")
    p.add_argument("--split", default="eigen", help="kitti: split file or shipped name (eigen -> test_files)")
    p.add_argument("--gt-depths", help="kitti: gt_depths.npz in split order (else velodyne_points are projected)")
    p.add_argument("--bags", nargs="+", help="bag: K error only, against /ground_truth/camera_info")
    p.add_argument("--drive", help="landmarks: a KITTI raw drive or odometry sequence folder")
    p.add_argument("--camera", type=int, default=2, help="landmarks: KITTI camera (default 2)")
    p.add_argument("--frame-range", default=None, metavar="A-B",
                   help="landmarks: the frames to use, e.g. 0-29 (default: all); they must move")
    p.add_argument("--onnx", help="run depth through this exported depth.onnx (onnxruntime) instead of torch")
    p.add_argument("--crop", choices=("garg", "none"), default="garg")
    p.add_argument("--no-median-scaling", action="store_true")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--json", help="also write the results here")
    p.set_defaults(func=run)


def _clips(args: argparse.Namespace, width: int, height: int):
    from selfcal_ros.errors import UserError
    from selfcal_ros.train.sources import bag_clips, parse_int_list, synthetic_clips

    if args.data == "synthetic":
        motions = [m.strip() for m in args.motions.split(",") if m.strip()]
        return synthetic_clips(motions, parse_int_list(args.seeds), args.frames, args.gt_width, args.gt_height)
    if args.data == "kitti":
        from selfcal_ros.data.kitti import load_split
        from selfcal_ros.evaluate.kitti_gt import NpzDepths, velodyne_depth
        from selfcal_ros.train.kitti_source import kitti_clips

        if not args.kitti_root:
            raise UserError("--data kitti needs --kitti-root DIR")
        source = NpzDepths(args.gt_depths, load_split(args.split, "test")) if args.gt_depths else velodyne_depth
        return kitti_clips(args.kitti_root, args.split, part="test", depth_source=source, neighbours=False)
    if not args.bags:
        raise UserError("--data bag needs --bags BAG [BAG ...]")
    return bag_clips(args.bags, width, height)


def run(args: argparse.Namespace) -> int:
    import json
    import shlex
    import sys
    from pathlib import Path

    from selfcal_ros.core.model import SelfCalModel
    from selfcal_ros.evaluate.report import format_table
    from selfcal_ros.evaluate.run import evaluate_depth, evaluate_intrinsics
    from selfcal_ros.train import default_model_path
    from selfcal_ros.train.ddp import resolve_device

    ckpt = args.checkpoint or str(default_model_path())
    device = resolve_device(args.device)
    model = SelfCalModel.load_checkpoint(ckpt, map_location=device).eval()
    cfg = model.config
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    if args.data == "landmarks":
        return _landmarks(args, model, ckpt, device)
    clips = _clips(args, cfg.width, cfg.height)
    if args.onnx:
        from selfcal_ros.export import OnnxDepth

        depth_fn = OnnxDepth(args.onnx)
    else:
        depth_fn = lambda img: model.predict_depth(img.to(device))  # noqa: E731
    depth = evaluate_depth(depth_fn, clips, cfg.width, cfg.height, args.crop, not args.no_median_scaling,
                           args.batch)
    truths = [c.truth for c in clips if c.truth is not None]
    intrinsics = evaluate_intrinsics(model.camera(), truths[0] if truths else None)
    title = (f"{Path(ckpt).name} ({cfg.encoder_layers}-layer, {cfg.width}x{cfg.height}) on {args.data}: "
             f"Eigen protocol, crop {args.crop}, {'no ' if args.no_median_scaling else ''}median scaling")
    print(format_table(depth, intrinsics, title))
    if args.json:
        result = {"command": shlex.join(["selfcal", *sys.argv[1:]]), "checkpoint": ckpt, "data": args.data,
                  "depth": depth, "intrinsics": intrinsics, "runtime": "onnxruntime" if args.onnx else "torch"}
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


def _landmarks(args: argparse.Namespace, model, ckpt: str, device) -> int:
    """--data landmarks: the net's depth on real frames against the window bundle's landmarks (no depth sensor)."""
    import json
    import shlex
    import sys
    from pathlib import Path

    import cv2
    import torch

    from selfcal_ros.core.cameras.pinhole import PinholeCamera
    from selfcal_ros.data.kitti import load_drive, load_image
    from selfcal_ros.errors import UserError
    from selfcal_ros.evaluate.landmarks import landmark_depths, sparse_depth_metrics
    from selfcal_ros.evaluate.report import format_table
    from selfcal_ros.train.sources import parse_int_list

    if not args.drive:
        raise UserError("--data landmarks needs --drive DIR (a KITTI raw drive or odometry sequence)")
    drive = load_drive(args.drive, args.camera)
    index = list(range(len(drive)))
    if args.frame_range:
        wanted = set(parse_int_list(args.frame_range))
        index = [i for i in index if i in wanted]
    if len(index) < 6:
        raise UserError(f"--frame-range {args.frame_range} selects {len(index)} of the drive's {len(drive)} "
                        "frames; the bundle needs at least 6")
    images = [load_image(drive.image_paths[i]) for i in index]
    K = drive.K
    camera = PinholeCamera(drive.width, drive.height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    refs = landmark_depths(images, camera, [float(drive.stamps_ns[i]) * 1e-9 for i in index])
    cfg = model.config

    def depth_of(i: int):
        x = cv2.resize(images[i], (cfg.width, cfg.height), interpolation=cv2.INTER_AREA)
        with torch.no_grad():
            img = torch.from_numpy(x).permute(2, 0, 1).float()[None].to(device) / 255
            return model.predict_depth(img)[0, 0].cpu().numpy()

    m = sparse_depth_metrics(depth_of, refs, (drive.width, drive.height))
    if not m["images"]:
        raise UserError(f"no keyframe of {drive.path} has 20 well-triangulated landmarks (frames that barely "
                        "move give none): choose moving frames with --frame-range")
    span = f"frames {index[0]}-{index[-1]}" if args.frame_range else "all frames"
    print(format_table({"landmarks": m}, None, f"{Path(ckpt).name} on {drive.path.name} ({span}): against "
                       f"{m['points']} bundle landmarks, per-image median scaling"))
    if args.json:
        result = {"command": shlex.join(["selfcal", *sys.argv[1:]]), "checkpoint": ckpt, "data": "landmarks",
                  "drive": str(drive.path), "frames": [index[0], index[-1]], "depth": {"landmarks": m}}
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0

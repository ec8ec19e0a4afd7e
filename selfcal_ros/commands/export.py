"""`selfcal export`: a checkpoint's depth and pose nets to ONNX, checked against torch with onnxruntime."""
from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export depth/pose nets to ONNX with a parity check")
    p.add_argument("checkpoint", nargs="?", help="model checkpoint (default: the bundled model)")
    p.add_argument("--out", default="onnx", help="output folder for depth.onnx and pose.onnx")
    p.add_argument("--no-pose", action="store_true", help="export the depth net only")
    p.add_argument("--tolerance", type=float, default=1e-3,
                   help="largest allowed relative depth difference torch vs onnxruntime")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json

    from selfcal_ros.core.model import SelfCalModel
    from selfcal_ros.export import check_parity, export_onnx
    from selfcal_ros.train import default_model_path

    ckpt = args.checkpoint or str(default_model_path())
    model = SelfCalModel.load_checkpoint(ckpt)
    paths = export_onnx(model, args.out, pose=not args.no_pose)
    parity = check_parity(model, paths)
    (paths["depth"].parent / "parity.json").write_text(json.dumps({"checkpoint": ckpt, **parity}, indent=1))
    print("exported " + ", ".join(str(p) for p in paths.values()))
    print("parity torch vs onnxruntime: " + ", ".join(f"{k}={v:.2e}" for k, v in parity.items()))
    if parity["depth_max_rel"] > args.tolerance:
        print(f"parity check FAILED: depth relative difference {parity['depth_max_rel']:.2e} > {args.tolerance}")
        return 1
    return 0

"""`selfcal replay BAG --report R.json [--plot R.png] [--params FILE] [--model CKPT]`."""
from __future__ import annotations

import argparse
import sys


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="run the online calibrator over a bag offline and write a report",
                       description="Replay a bag through the same OnlineCalibrator the node runs (deterministic), "
                       "and write the report JSON (DESIGN.md §3) and optionally a plot.")
    p.add_argument("bag", help="bag folder (or .mcap / .db3) with /camera/image_raw and /camera/camera_info")
    p.add_argument("--report", required=True, metavar="R.json", help="report JSON to write")
    p.add_argument("--plot", metavar="R.png", help="plot of fx, fy, cx, cy against time")
    p.add_argument("--params", metavar="FILE", help="node parameter YAML (e.g. launch_configs/synthetic.yaml)")
    p.add_argument("--model", metavar="CKPT", help="checkpoint (default: model_path of --params, else the bundled one)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), help="override the device parameter")
    p.add_argument("--camera-model", choices=("pinhole", "ucm", "eucm", "ds"),
                   help="override the camera_model parameter: a fisheye (ucm, eucm, ds) for a bag whose camera_info "
                   "is equidistant")
    p.add_argument("-q", "--quiet", action="store_true", help="no per-round log")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from selfcal_ros.params import check_value, defaults, load_params_yaml
    from selfcal_ros.replay import plot_report, replay, write_report

    params = load_params_yaml(args.params) if args.params else defaults()
    if args.model:
        params["model_path"] = check_value("model_path", args.model)
    if args.device:
        params["device"] = args.device
    if args.camera_model:
        params["camera_model"] = check_value("camera_model", args.camera_model)
    log = None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    report = replay(args.bag, params, log=log)
    if report["damage"]:
        print(f"warning: {report['damage']}", file=sys.stderr, flush=True)
    write_report(report, args.report)
    if args.plot:
        plot_report(report, args.plot)
    err = report["error"]
    final = report["final"]
    print(f"{report['frames']} frames, {report['rounds']} rounds, {report['steps']} steps, {report['wall_s']:.1f} s; "
          f"{sum(g['accepted'] for g in report['gate'])} accepted")
    if final:
        print("final   " + "  ".join(f"{k} {v:8.2f}" for k, v in final.items()))
    if report["truth"]:
        print("truth   " + "  ".join(f"{k} {v:8.2f}" for k, v in report["truth"].items()))
    if err:
        print(f"error   fx {err['fx_pct']:+.2f} %  fy {err['fy_pct']:+.2f} %  cx {err['cx_px']:+.2f} px  "
              f"cy {err['cy_px']:+.2f} px" + "".join(f"  {k[:-4]} {v:+.4f}" for k, v in err.items()
                                                    if k.endswith("_abs")))
    if report.get("equidistant"):
        print(f"published as equidistant K, D: fit RMS {report['equidistant']['fit_rms_px']:.3f} px")
    print(f"last decision: {report['reason']}")
    return 0

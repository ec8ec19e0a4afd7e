"""`selfcal synth OUT`: render a synthetic driving sequence with known K, depth and poses into a bag or KITTI layout."""
from __future__ import annotations

import argparse

from selfcal_ros.data.motion import MOTIONS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="render a synthetic sequence with ground-truth K, depth and poses",
                       description="Render a textured synthetic street along a chosen motion. Default: a ROS 2 "
                       "bag (a rosbag2 folder) with /camera/image_raw (rgb8), /camera/camera_info (the nominal K) "
                       "and /ground_truth/camera_info (the true K). --format kitti writes the KITTI raw layout "
                       "instead, plus GT depth and poses. Same seed, same output.")
    p.add_argument("out", help="output bag folder (e.g. seq.mcap), or the KITTI root folder with --format kitti")
    p.add_argument("--motion", choices=MOTIONS, default="turns",
                   help="turns: S-curves, yaw 0.5-1 deg/frame plus pitch/roll; straight: forward only; "
                   "stationary: no motion; mixed: segments of the first three; corner: one 98 deg turn at up to "
                   "2 deg/frame, like a real intersection (default: turns)")
    p.add_argument("--frames", type=int, default=40, help="number of frames at 10 Hz (default 40)")
    p.add_argument("--seed", type=int, default=0, help="scene, texture and motion seed (default 0)")
    p.add_argument("--width", type=int, default=None, help="image width (default 640)")
    p.add_argument("--height", type=int, default=None, help="image height (default 192; 480 for fisheye models)")
    p.add_argument("--camera-model", choices=("pinhole", "ucm", "eucm", "ds"), default="pinhole",
                   help="pinhole, or a fisheye: ucm (unified), eucm (extended unified), ds (double sphere); a "
                   "fisheye bag's camera_info is 'equidistant' (Kannala-Brandt K, D fitted to the model) and its "
                   "depth (--format kitti) is the range along the ray (default pinhole)")
    for name in ("fx", "fy", "cx", "cy"):
        p.add_argument(f"--{name}", type=float, default=None,
                       help=f"true {name} in pixels (default: KITTI's P_rect_02 scaled to the size; fisheye: the "
                       "--fov lens spanning the image width, centred)")
    p.add_argument("--alpha", type=float, default=None,
                   help="fisheye alpha (ucm/eucm/ds; defaults 0.65 / 0.62 / 0.6)")
    p.add_argument("--beta", type=float, default=None, help="eucm beta (default 1.05)")
    p.add_argument("--xi", type=float, default=None, help="ds xi (default -0.2)")
    p.add_argument("--fov", type=float, default=190.0, metavar="DEG",
                   help="fisheye lens field of view: black outside its image circle (default 190)")
    p.add_argument("--pitch-roll", type=float, default=0.3, metavar="DEG",
                   help="suspension pitch and roll rate in deg/frame for turns; 0 = yaw only (default 0.3)")
    p.add_argument("--nominal-error", type=float, default=0.0, metavar="E",
                   help="/camera/camera_info K off by this fraction per parameter, seeded direction (default 0)")
    # Realism (issue 15): each seeded, 0 = off, so default outputs stay byte for byte what they were.
    p.add_argument("--movers", type=int, default=0, metavar="N",
                   help="N cars (4.5 x 1.8 x 1.5 m) driving along the street at 5-12 m/s, alternately with the "
                   "camera (right lane) and oncoming (left lane): a rigid-scene violation, in the GT depth too "
                   "(default 0)")
    p.add_argument("--noise", type=float, default=0.0, metavar="SIGMA",
                   help="Gaussian sensor noise, std in grey levels per pixel and channel (default 0)")
    p.add_argument("--exposure", type=float, default=0.0, metavar="AMP",
                   help="per-frame global gain drifting smoothly within 1 +- AMP, with occasional steps; "
                   "AMP in [0, 1) (default 0)")
    p.add_argument("--blur", type=float, default=0.0, metavar="PX",
                   help="motion blur: a PX pixels long line kernel along the rotational image motion, "
                   "horizontal without rotation (default 0)")
    p.add_argument("--distortion", choices=("none", "plumb_bob"), default="none",
                   help="lens distortion of a pinhole camera: raw, distorted frames, with the true D in both "
                   "camera_info topics (default none)")
    for name, what in (("k1", "radial"), ("k2", "radial"), ("p1", "tangential"), ("p2", "tangential"),
                       ("k3", "radial")):
        p.add_argument(f"--{name}", type=float, default=0.0, help=f"plumb_bob {what} coefficient (default 0)")
    for name in ("k1", "k2"):
        p.add_argument(f"--nominal-{name}", type=float, default=None,
                       help=f"the nominal camera_info's {name}, when it is to be wrong (default: the lens' own; a "
                       "bag to try refine_distortion on)")
    p.add_argument("--format", choices=("bag", "kitti"), default="bag", help="output format (default bag)")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="bag storage (default mcap)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output bag")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np
    from tqdm import tqdm

    from selfcal_ros.core.cameras.distorted import LensDistortion
    from selfcal_ros.data.bags import write_sequence_bag
    from selfcal_ros.data.synthetic import FRAME_ID, SyntheticRenderer, SyntheticSequence, write_kitti
    from selfcal_ros.errors import UserError

    fisheye = args.camera_model != "pinhole"
    width = args.width if args.width is not None else 640
    height = args.height if args.height is not None else (480 if fisheye else 192)
    if not fisheye:
        for name in ("alpha", "beta", "xi"):
            if getattr(args, name) is not None:
                raise UserError(f"--{name} needs a fisheye --camera-model (ucm, eucm or ds)")
    if args.beta is not None and args.camera_model != "eucm":
        raise UserError("--beta is a parameter of --camera-model eucm only")
    if args.xi is not None and args.camera_model != "ds":
        raise UserError("--xi is a parameter of --camera-model ds only")
    d = [args.k1, args.k2, args.p1, args.p2, args.k3]
    if args.distortion == "none" and any(d):
        raise UserError("--k1/--k2/--p1/--p2/--k3 need --distortion plumb_bob")
    lens = LensDistortion.from_camera_info({"distortion_model": "plumb_bob", "d": d}) \
        if args.distortion == "plumb_bob" else None
    if args.distortion == "plumb_bob" and (lens is None or args.format != "bag"):
        raise UserError("--distortion plumb_bob needs a non-zero --k1 ... and --format bag")
    wrong = {n: getattr(args, f"nominal_{n}") for n in ("k1", "k2")}
    if lens is None and any(v is not None for v in wrong.values()):
        raise UserError("--nominal-k1/--nominal-k2 need --distortion plumb_bob")
    nominal_lens = (lens.with_radial(*(lens.coeffs[i] if v is None else v for i, v in enumerate(wrong.values())))
                    if lens is not None and any(v is not None for v in wrong.values()) else None)
    try:
        r = SyntheticRenderer(args.motion, args.frames, args.seed, width, height, args.fx, args.fy,
                              args.cx, args.cy, args.pitch_roll, args.nominal_error, args.camera_model,
                              args.alpha, args.beta, args.xi, args.fov, args.movers, args.noise, args.exposure,
                              args.blur, lens, nominal_lens)
    except ValueError as e:
        raise UserError(str(e)) from None
    bar = tqdm(total=len(r), desc="synth", unit="frame", leave=False, disable=None)   # bar on a terminal only
    if args.format == "bag":
        def frames():
            for stamp, image, _ in r.frames():
                yield stamp, image
                bar.update()
        out = write_sequence_bag(args.out, frames(), r.camera_info(nominal=True), r.camera_info(nominal=False),
                                 storage=args.storage, encoding="rgb8", frame_id=FRAME_ID, overwrite=args.overwrite)
    else:
        images = np.empty((len(r), r.height, r.width, 3), np.uint8)
        depth = np.empty((len(r), r.height, r.width), np.float32)
        for i in range(len(r)):
            images[i], depth[i] = r.render(i)
            bar.update()
        seq = SyntheticSequence(images, depth, r.poses, r.K, r.K_nominal, r.stamps_ns / 1e9, r.motion,
                                list(r.labels), r.stamps_ns, r.camera_model, r.valid, r.camera, r.camera_nominal)
        try:
            out = write_kitti(seq, Path(args.out), drive=args.seed % 10000)
        except OSError as e:
            raise UserError(f"cannot write {args.out}: {e}") from None
    bar.close()
    K = r.K
    shape = "".join(f" {k}={v:.4f}" for k, v in list(r.camera.as_dict().items())[4:]) if fisheye else ""
    print(f"wrote {out}: {len(r)} frames {r.width}x{r.height}, motion {r.motion}, camera {r.camera_model}, "
          f"true fx={K[0, 0]:.4f} fy={K[1, 1]:.4f} cx={K[0, 2]:.4f} cy={K[1, 2]:.4f}{shape}{_realism(args)}")
    return 0


def _realism(args: argparse.Namespace) -> str:
    """The realism options given, for the summary line ("" when none)."""
    on = [f"{k} {getattr(args, k):g}" for k in ("movers", "noise", "exposure", "blur") if getattr(args, k)]
    if args.distortion != "none":
        on.append(f"{args.distortion} D " + " ".join(f"{getattr(args, k):g}" for k in ("k1", "k2", "p1", "p2", "k3")))
        on += [f"nominal {k} {getattr(args, f'nominal_{k}'):g}" for k in ("k1", "k2")
               if getattr(args, f"nominal_{k}") is not None]
    return f", {', '.join(on)}" if on else ""

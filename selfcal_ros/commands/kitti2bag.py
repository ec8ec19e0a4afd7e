"""`selfcal kitti2bag DRIVE_DIR OUT`: one camera of a KITTI raw drive -> a ROS 2 bag (image + nominal/true info)."""
from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("kitti2bag", help="convert a KITTI raw drive or odometry sequence to a ROS 2 bag",
                       description="Convert image_0N of a KITTI raw drive (calib_cam_to_cam.txt in the date folder "
                       "or the drive), or image_N of an odometry sequence (calib.txt, times.txt), to a bag: /camera/image_raw (rgb8 for cameras 2, 3; mono8 for 0, 1) with the "
                       "drive's timestamps (10 Hz when it has none), /camera/camera_info (nominal K) and "
                       "/ground_truth/camera_info (P_rect_0N, or PN).")
    p.add_argument("drive", help="drive folder, e.g. 2011_09_26/2011_09_26_drive_0001_sync, or an odometry "
                   "sequence, e.g. sequences/00")
    p.add_argument("out", help="output bag folder, e.g. drive.mcap")
    p.add_argument("--camera", type=int, choices=(0, 1, 2, 3), default=2, help="KITTI camera (default 2)")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="bag storage (default mcap)")
    p.add_argument("--nominal-error", type=float, default=0.0, metavar="E",
                   help="/camera/camera_info K off by this fraction per parameter (default 0)")
    p.add_argument("--seed", type=int, default=0, help="seed of the nominal-error directions (default 0)")
    p.add_argument("--nominal-k", type=float, nargs=4, default=None, metavar=("FX", "FY", "CX", "CY"),
                   help="/camera/camera_info K exactly these values, in pixels of the images (instead of "
                   "--nominal-error): a known starting K")
    p.add_argument("--raw", action="store_true",
                   help="the raw, distorted frames (raw_distorted_0N/ or image_0N/) with K_0N and plumb_bob D_0N "
                   "in both camera_info topics, instead of the rectified ones with P_rect_0N")
    p.add_argument("--frame-id", default=None, help="header frame_id (default: KITTI camera name)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output bag")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np
    from tqdm import tqdm

    from selfcal_ros.data.bags import write_sequence_bag
    from selfcal_ros.data.camerainfo import camera_info_dict, perturb_K
    from selfcal_ros.data.kitti import load_drive
    from selfcal_ros.errors import UserError

    if not 0 <= args.nominal_error < 1:
        raise UserError(f"--nominal-error must be in [0, 1), got {args.nominal_error}")
    if args.nominal_k is not None and args.nominal_error:
        raise UserError("give --nominal-k or --nominal-error, not both")
    drive = load_drive(args.drive, args.camera, raw=args.raw)
    frame_id = args.frame_id or drive.frame_id
    truth = camera_info_dict(drive.K, drive.width, drive.height, frame_id, drive.d)
    K0 = perturb_K(drive.K, args.nominal_error, args.seed)
    if args.nominal_k is not None:
        fx, fy, cx, cy = args.nominal_k
        if not all(np.isfinite(args.nominal_k)) or fx <= 0 or fy <= 0:
            raise UserError(f"--nominal-k needs finite values and positive focal lengths, got {args.nominal_k}")
        K0 = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    nominal = camera_info_dict(K0, drive.width, drive.height, frame_id, drive.d)   # a wrong K, the lens' D held

    def frames():
        for stamp, image in tqdm(zip(drive.stamps_ns, drive.images()), total=len(drive), desc="kitti2bag",
                                 unit="frame", leave=False, disable=None):   # bar on a terminal only
            if image.shape[:2] != (drive.height, drive.width):
                raise UserError(f"frame sizes differ within {drive.path}: {image.shape[1]}x{image.shape[0]} vs "
                                f"{drive.width}x{drive.height}")
            yield int(stamp), image

    out = write_sequence_bag(args.out, frames(), nominal, truth, storage=args.storage,
                             encoding="rgb8" if drive.colour else "mono8", frame_id=frame_id,
                             overwrite=args.overwrite)
    K = drive.K
    print(f"wrote {out}: {len(drive)} frames {drive.width}x{drive.height} from camera {drive.camera}, "
          f"fx={K[0, 0]:.4f} fy={K[1, 1]:.4f} cx={K[0, 2]:.4f} cy={K[1, 2]:.4f}"
          + (f", plumb_bob D {' '.join(f'{x:g}' for x in drive.d)}" if drive.d else ""))
    return 0

"""Real KITTI frames with a turn added: the shared 78 real frames, each re-rendered through a known camera rotation.

Why: the only real driving frames in ../shared barely rotate (1.3 deg in all), so they cannot show whether a turn
calibrates on real pixels. A camera rotated about its own centre sees exactly the homography K R K^-1 of what the
real camera saw, at any depth. So warping each real frame by a smooth yaw ramp (and a little pitch and roll) gives
a clip with real texture, real parallax from the real forward motion, real moving cars, sensor noise and
exposure, and a K that is still exactly P_rect_02. What the warp cannot give: content beyond the real field of
view (it is black), and a rotation coupled to the path the way a real car's is.

The clip (frames 0-50, where the car still moves): yaw ramps from -yaw to +yaw (default 24 deg in all, ~0.5 deg
a frame), pitch and roll are slow sinusoids (default 1.5 and 1.0 deg). Each start of bench_starts.STARTS is
replayed through `selfcal replay` with launch_configs/kitti.yaml; with --colmap, COLMAP runs on the same frames.

    python bench/bench_kitti_rotated.py [--yaw 12] [--no-crop] [--pitch 1.5] [--roll 1.0] [--frames 51] [--colmap]
                                        [--starts 0,1,2,3] [--out F]
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
KITTI = REPO.parent / "shared" / "data" / "kitti_raw_2011_09_26_sfnd78"
K_TRUE = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.8540], [0.0, 0.0, 1.0]])
sys.path.insert(0, str(REPO / "bench"))
from bench_starts import STARTS, _replay  # noqa: E402
from colmap import run_colmap  # noqa: E402
from measure import cpu_model  # noqa: E402


def _rot(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """R (3, 3) taking rays of the real camera (x right, y down, z forward) into the virtual one; angles in rad."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])       # about the camera's y (down) axis: yaw
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])       # about x: pitch
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])       # about z: roll
    return Rz @ Rx @ Ry


def _valid_box(mask: np.ndarray) -> tuple[int, int, int, int]:
    """The largest box (x0, y0, x1, y1) that a greedy shrink of the mask's bounding box finds all True."""
    ys, xs = np.nonzero(mask)
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    while not mask[y0:y1, x0:x1].all():
        bad = ~mask[y0:y1, x0:x1]
        sides = {"l": bad[:, 0].mean(), "r": bad[:, -1].mean(), "t": bad[0].mean(), "b": bad[-1].mean()}
        side = max(sides, key=sides.get)
        x0, x1, y0, y1 = x0 + (side == "l"), x1 - (side == "r"), y0 + (side == "t"), y1 - (side == "b")
    return int(x0), int(y0), int(x1), int(y1)


def rotate_frames(images: list[np.ndarray], K_true: np.ndarray, yaw_deg: float = 12.0, pitch_deg: float = 1.5,
                  roll_deg: float = 1.0, crop: bool = True) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """Frames (H, W, 3) uint8 of a pinhole K_true (3, 3), each re-rendered through the rotation profile.

    Returns the images, their true K (3, 3) and the yaw of each frame in degrees (N,). With `crop` the frames are
    cut to the box that every warped frame fills (native pixels, no black border, so no corner sits on an edge
    that is not in the scene; K's principal point moves with the cut); without it they keep their size, black
    where the real camera saw nothing."""
    u = np.linspace(-1.0, 1.0, len(images))
    yaw = np.deg2rad(yaw_deg) * u
    pitch = np.deg2rad(pitch_deg) * np.sin(2.5 * np.pi * (u + 1) / 2)
    roll = np.deg2rad(roll_deg) * np.sin(1.5 * np.pi * (u + 1) / 2 + 0.7)
    Kinv = np.linalg.inv(K_true)
    out, valid = [], None
    for img, y, p, r in zip(images, yaw, pitch, roll):
        Hm = K_true @ _rot(y, p, r) @ Kinv
        size = (img.shape[1], img.shape[0])
        out.append(cv2.warpPerspective(img, Hm, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                       borderValue=0))
        seen = cv2.warpPerspective(np.ones(img.shape[:2], np.uint8), Hm, size, flags=cv2.INTER_NEAREST) > 0
        valid = seen if valid is None else valid & seen
    K = np.array(K_true, np.float64)
    if crop:
        x0, y0, x1, y1 = _valid_box(cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0)
        out = [np.ascontiguousarray(im[y0:y1, x0:x1]) for im in out]
        K[0, 2] -= x0
        K[1, 2] -= y0
    return out, K, np.rad2deg(yaw)


def rotated_frames(frames: int = 51, yaw_deg: float = 12.0, pitch_deg: float = 1.5, roll_deg: float = 1.0,
                   crop: bool = True) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """The first `frames` shared real KITTI frames through `rotate_frames`."""
    files = sorted(glob.glob(str(KITTI / "2011_09_26" / "*" / "image_02" / "data" / "*.png")))[:frames]
    if len(files) < frames:
        raise SystemExit(f"need {frames} frames in {KITTI}, found {len(files)}")
    images = [cv2.cvtColor(cv2.imread(f), cv2.COLOR_BGR2RGB) for f in files]
    return rotate_frames(images, K_TRUE, yaw_deg, pitch_deg, roll_deg, crop)


def _bag(images: list[np.ndarray], Kn: np.ndarray, K: np.ndarray, path: Path) -> Path:
    from selfcal_ros.data.bags import write_sequence_bag
    from selfcal_ros.data.camerainfo import camera_info_dict

    H, W = images[0].shape[:2]
    stamps = 1_317_000_000_000_000_000 + np.arange(len(images), dtype=np.int64) * 100_000_000
    return write_sequence_bag(path, ((int(s), im) for s, im in zip(stamps, images)),
                              camera_info_dict(Kn, W, H, "camera_color_left"),
                              camera_info_dict(K, W, H, "camera_color_left"), storage="mcap", encoding="rgb8",
                              frame_id="camera_color_left", overwrite=True)


def _hold_classes(gate: list[dict]) -> dict[str, int]:
    """Rounds per hold reason, by the reason's class ("hold: uncertain, 1-sigma ..." -> "uncertain")."""
    out: dict[str, int] = {}
    for g in gate:
        if not g["accepted"]:
            key = re.split(r"[,(;]", g["reason"].removeprefix("hold: "), maxsplit=1)[0].strip()
            out[key] = out.get(key, 0) + 1
    return out


def _confident_rounds(gate: list[dict], truth: dict[str, float]) -> list[dict]:
    """The rounds whose candidate passed the uncertainty rule's class of checks (held only by stability, the
    change or the A/B), with their error: what the later rules had to stop."""
    late = ("unstable", "candidate within", "A/B")
    return [{"round": g["round"], "reason": g["reason"][:80],
             "fx_pct": round(100 * (g["candidate"]["fx"] / truth["fx"] - 1), 2),
             "cx_px": round(g["candidate"]["cx"] - truth["cx"], 2),
             "cy_px": round(g["candidate"]["cy"] - truth["cy"], 2)}
            for g in gate if not g["accepted"] and any(k in g["reason"] for k in late)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=51)
    ap.add_argument("--yaw", type=float, default=12.0, help="yaw ramps from -YAW to +YAW degrees")
    ap.add_argument("--no-crop", action="store_true", help="keep 1242x375 with the black border")
    ap.add_argument("--pitch", type=float, default=1.5, help="pitch amplitude, degrees")
    ap.add_argument("--roll", type=float, default=1.0, help="roll amplitude, degrees")
    ap.add_argument("--starts", default="0,1,2,3", help="indices into bench_starts.STARTS")
    ap.add_argument("--colmap", action="store_true", help="also run COLMAP (PINHOLE) on the same frames")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "kitti_rotated.json"))
    args = ap.parse_args()
    if not KITTI.is_dir():
        print(f"skipped: {KITTI} is absent")
        return 0
    images, K, yaw = rotated_frames(args.frames, args.yaw, args.pitch, args.roll, crop=not args.no_crop)
    truth = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
    rows = []
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        for i in (int(s) for s in args.starts.split(",")):
            s, dcx, dcy = STARTS[i]
            Kn = K.copy()
            Kn[0, 0] *= s
            Kn[1, 1] *= s
            Kn[0, 2] += dcx
            Kn[1, 2] += dcy
            r, wall = _replay(_bag(images, Kn, K, tmp / f"s{i}.mcap"), tmp / f"s{i}.json", "kitti.yaml")
            accepted = [g for g in r["gate"] if g["accepted"]]
            nominal_err = {"fx_pct": 100 * (s - 1), "cx_px": dcx, "cy_px": dcy}
            row = {"start": {"f_scale": s, "dcx_px": dcx, "dcy_px": dcy}, "nominal_error": nominal_err,
                   "selfcal": {"error": r["error"], "final": r["final"], "accepted": len(accepted),
                               "wall_s": round(wall, 1),
                               "first_accept_wall_s": round(accepted[0]["wall_s"], 2) if accepted else None,
                               "holds": _hold_classes(r["gate"]),
                               "best_candidate_sigma_rounds": _confident_rounds(r["gate"], truth)}}
            if args.colmap:
                nominal = {"fx": Kn[0, 0], "fy": Kn[1, 1], "cx": Kn[0, 2], "cy": Kn[1, 2]}
                c = run_colmap(np.stack(images), nominal, truth, tmp / f"colmap_{i}", timeout_s=900.0, threads=2)
                row["colmap"] = {"error": c.get("error"), "wall_s": round(c.get("wall_s", float("nan")), 1),
                                 "produced_calibration": c.get("produced_calibration")}
            print(json.dumps(row), flush=True)
            rows.append(row)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    doc = {"commit": commit, "command": "python bench/bench_kitti_rotated.py " + " ".join(sys.argv[1:]),
           "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "machine": cpu_model(),
           "loadavg": os.getloadavg(), "frames": args.frames, "yaw_total_deg": float(yaw[-1] - yaw[0]),
           "pitch_deg": args.pitch, "roll_deg": args.roll, "size": [images[0].shape[1], images[0].shape[0]],
           "truth": truth, "rows": rows}
    Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

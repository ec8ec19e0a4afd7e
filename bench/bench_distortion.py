"""A lens with distortion, side by side: selfcal with the D held, selfcal with k1, k2 refined from a nominal k1
30 % off (refine_distortion), selfcal with the D left out (the old behaviour), COLMAP with a lens model (OPENCV:
fx, fy, cx, cy, k1, k2, p1, p2 refined) and COLMAP as a pinhole, on the same distorted frames.

Synthetic turns (60 frames) through a plumb_bob lens k1 -0.28, k2 0.07 (EuRoC-like), the nominal's focal 15 %
long, its principal point the true one, its D the true one ("held") or with k1 x 0.7 ("refine"). Cases: seeds 0-4
at 640x192 and seed 21 at 1242x375; the D-ignored run and COLMAP on seed 0 and seed 21 only. Then KITTI's raw
camera-2 lens (k3 -0.068), D held, seed 5 at 640x192 and seed 22 at 1242x375. Writes
bench/results/distortion.json with the commit, command, date, machine and load.

    python bench/bench_distortion.py [--no-colmap] [--out FILE]
    python bench/bench_distortion.py --refine-seeds 5 6 7 8 9 --out FILE   # only the refine runs, other 640 seeds
    python bench/bench_distortion.py --refine-seeds 23 24 --refine-size 1242 375 --out FILE    # ... other sizes
    python bench/bench_distortion.py --refine-seeds 0 1 --hold-k2 --out FILE   # probe: k1 alone (bench/hold_k2.py)
    python bench/bench_distortion.py --refine-seeds 5 6 --held --out FILE      # the D-held runs on those seeds
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
from bench_starts import _replay  # noqa: E402
from colmap import KEYS, run_colmap  # noqa: E402
from measure import cpu_model, last_sigma_fx_pct  # noqa: E402

CASES = ((0, 640, 192), (1, 640, 192), (2, 640, 192), (3, 640, 192), (4, 640, 192), (21, 1242, 375))
# KITTI's raw camera-2 lens (calib_cam_to_cam D_02, k3 != 0: Cal3DS2 holds its two-term fit, the rest is a
# per-observation correction): D held only (refine_distortion estimates k1, k2 with k3 held)
KITTI_D = (-0.3691481, 0.1968681, 0.001353473, 0.0005677587, -0.06770705)
K3_CASES = ((5, 640, 192), (22, 1242, 375))
FULL = {0, 21}               # seeds that also get the D-ignored run and COLMAP
D = (-0.28, 0.07, 0.0, 0.0, 0.0)
K1_SCALE = 0.7               # refine: the nominal's k1 30 % off
HOLD_K2 = REPO / "bench" / "hold_k2.py"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-colmap", action="store_true")
    ap.add_argument("--refine-seeds", type=int, nargs="*", default=None,
                    help="only the refine runs, on these seeds at 640x192 or --refine-size (no D-held, D-ignored, "
                         "COLMAP or k3 cases)")
    ap.add_argument("--refine-size", type=int, nargs=2, default=(640, 192), metavar=("W", "H"),
                    help="with --refine-seeds: the image size (default 640 192)")
    ap.add_argument("--hold-k2", action="store_true",
                    help="with --refine-seeds: replay through bench/hold_k2.py (k2 held at the nominal, k1 refined)")
    ap.add_argument("--held", action="store_true",
                    help="with --refine-seeds: the D-held runs on those seeds instead of the refine runs")
    ap.add_argument("--k2-scale", type=float, default=1.0,
                    help="with --refine-seeds: the nominal's k2 as this multiple of the true one (default 1)")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "distortion.json"))
    args = ap.parse_args()
    if args.hold_k2 and args.refine_seeds is None:
        ap.error("--hold-k2 needs --refine-seeds")
    from selfcal_ros.core.cameras.distorted import LensDistortion
    from selfcal_ros.data.synthetic import generate, write_bag

    import yaml

    lens = LensDistortion("plumb_bob", D)
    rows = []
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        doc = yaml.safe_load((REPO / "launch_configs" / "synthetic.yaml").read_text())
        doc["recalibrator"]["ros__parameters"]["refine_distortion"] = True
        refine_params = tmp / "refine.yaml"
        refine_params.write_text(yaml.safe_dump(doc))
        cases = CASES if args.refine_seeds is None else tuple((s, *args.refine_size) for s in args.refine_seeds)
        for seed, w, h in cases:
            seq = generate("turns", 60, seed, w, h, distortion=lens)
            K = seq.K
            truth = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
            seq.K_nominal = K.copy()
            seq.K_nominal[0, 0] *= 1.15
            seq.K_nominal[1, 1] *= 1.15
            row: dict = {"seed": seed, "size": [w, h], "d": list(D)}
            runs = [("selfcal_d_held", lens, None, "synthetic.yaml"),
                    ("selfcal_refine", lens, lens.with_radial(K1_SCALE * D[0], args.k2_scale * D[1]),
                     str(refine_params))]
            if args.refine_seeds is not None:
                runs = runs[:1] if args.held else runs[1:]
                if not args.held:
                    row["k2_held"], row["nominal_k2"] = args.hold_k2, args.k2_scale * D[1]
            elif seed in FULL:
                runs.append(("selfcal_d_ignored", None, None, "synthetic.yaml"))
            for name, d, nominal_d, params in runs:
                seq.distortion, seq.distortion_nominal = d, nominal_d    # what the bag's camera_infos say
                r, wall = _replay(write_bag(seq, tmp / f"{name}_{seed}.mcap", overwrite=True),
                                  tmp / f"{name}_{seed}.json", params, HOLD_K2 if args.hold_k2 else None)
                row[name] = {"error": r["error"], "accepted": sum(g["accepted"] for g in r["gate"]),
                             "wall_s": round(wall, 1), "reason": r["reason"][:120], "published_d": r["distortion"],
                             "sigma_fx_pct": last_sigma_fx_pct(r)}
            if not args.no_colmap and seed in FULL and args.refine_seeds is None:
                nominal = {"fx": seq.K_nominal[0, 0], "fy": seq.K_nominal[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
                for model in ("OPENCV", "PINHOLE"):
                    c = run_colmap(seq.images, nominal, truth, tmp / f"colmap_{model}_{seed}", timeout_s=900.0,
                                   threads=2, camera_model=model)
                    row[f"colmap_{model.lower()}"] = {
                        "error": c.get("error"), "wall_s": round(c.get("wall_s", float("nan")), 1),
                        "produced_calibration": c.get("produced_calibration"),
                        "lens": {k: c.get(k) for k in ("k1", "k2", "p1", "p2") if c.get(k) is not None}}
            print(json.dumps(row), flush=True)
            rows.append(row)
        k3 = LensDistortion("plumb_bob", KITTI_D)
        for seed, w, h in (K3_CASES if args.refine_seeds is None else ()):
            # KITTI raw's own focal-to-width ratio (959.8 / 1392): at the rectified K the image corners lie past
            # where this lens' radial profile turns back (r_d max 0.81)
            seq = generate("turns", 60, seed, w, h, fx=0.69 * w, fy=0.69 * w, distortion=k3)
            seq.K_nominal = seq.K.copy()
            seq.K_nominal[0, 0] *= 1.15
            seq.K_nominal[1, 1] *= 1.15
            r, wall = _replay(write_bag(seq, tmp / f"k3_{seed}.mcap", overwrite=True), tmp / f"k3_{seed}.json")
            row = {"seed": seed, "size": [w, h], "d": list(KITTI_D), "selfcal_d_held": {
                "error": r["error"], "accepted": sum(g["accepted"] for g in r["gate"]), "wall_s": round(wall, 1),
                "reason": r["reason"][:120], "published_d": r["distortion"]}}
            print(json.dumps(row), flush=True)
            rows.append(row)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    doc = {"commit": commit, "command": "python bench/bench_distortion.py " + " ".join(sys.argv[1:]),
           "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "machine": cpu_model(),
           "loadavg": os.getloadavg(), "motion": "turns", "frames": 60,
           "nominal": f"focal x 1.15, pp true, D true (held) or k1 x {K1_SCALE} (refine)",
           "keys": list(KEYS), "rows": rows}
    Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""A lens with distortion, side by side: selfcal with the D held, selfcal with the D left out (the old behaviour),
COLMAP with a lens model (OPENCV: fx, fy, cx, cy, k1, k2, p1, p2 refined) and COLMAP as a pinhole, on the same
distorted frames.

Synthetic turns (60 frames) through a plumb_bob lens k1 -0.28, k2 0.07 (EuRoC-like), the nominal's focal 15 %
long, its principal point and (for "held") its D the true ones. Cases: seed 0 at 640x192 and seed 21 at 1242x375.
Writes bench/results/distortion.json with the commit, command, date, machine and load.

    python bench/bench_distortion.py [--no-colmap] [--out FILE]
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
from measure import cpu_model  # noqa: E402

CASES = ((0, 640, 192), (21, 1242, 375))
D = (-0.28, 0.07, 0.0, 0.0, 0.0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-colmap", action="store_true")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "distortion.json"))
    args = ap.parse_args()
    from selfcal_ros.core.distortion import LensDistortion
    from selfcal_ros.data.synthetic import generate, write_bag

    lens = LensDistortion("plumb_bob", D)
    rows = []
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        for seed, w, h in CASES:
            seq = generate("turns", 60, seed, w, h, distortion=lens)
            K = seq.K
            truth = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
            seq.K_nominal = K.copy()
            seq.K_nominal[0, 0] *= 1.15
            seq.K_nominal[1, 1] *= 1.15
            row: dict = {"seed": seed, "size": [w, h], "d": list(D)}
            for name, keep in (("selfcal_d_held", True), ("selfcal_d_ignored", False)):
                seq.distortion = lens if keep else None        # what the bag's camera_info says
                r, wall = _replay(write_bag(seq, tmp / f"{name}_{seed}.mcap", overwrite=True),
                                  tmp / f"{name}_{seed}.json")
                row[name] = {"error": r["error"], "accepted": sum(g["accepted"] for g in r["gate"]),
                             "wall_s": round(wall, 1), "reason": r["reason"][:120]}
            if not args.no_colmap:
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
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    doc = {"commit": commit, "command": "python bench/bench_distortion.py " + " ".join(sys.argv[1:]),
           "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "machine": cpu_model(),
           "loadavg": os.getloadavg(), "motion": "turns", "frames": 60, "nominal": "focal x 1.15, pp and D true",
           "keys": list(KEYS), "rows": rows}
    Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Realistic corners: one 98 deg turn in 51 frames at 1242x375 with 3 independently moving cars, sensor noise
(2 grey levels) and a drifting exposure (+-20 %), from a 10 % wrong nominal, replayed through the default window
estimator. Per seed: the published error against the nominal's, the accepts, and whether any parameter ended worse
than the nominal. Writes bench/results/corner_realism.json with the commit, command, date, machine and load.

    python bench/bench_corner_realism.py [--seeds 5 6 7 8 9] [--out FILE]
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
BIN = Path(sys.executable).parent
sys.path.insert(0, str(REPO / "bench"))
from bench_starts import _replay  # noqa: E402
from measure import cpu_model  # noqa: E402

SYNTH = ["--motion", "corner", "--frames", "51", "--nominal-error", "0.1", "--movers", "3", "--noise", "2",
         "--exposure", "0.2", "--width", "1242", "--height", "375"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[5, 6, 7, 8, 9])
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "corner_realism.json"))
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as td:
        for seed in args.seeds:
            bag = Path(td) / f"c{seed}.mcap"
            out = subprocess.run([str(BIN / "selfcal"), "synth", str(bag), "--seed", str(seed), *SYNTH],
                                 capture_output=True, text=True)
            if out.returncode != 0:
                raise RuntimeError(out.stderr[-2000:])
            r, wall = _replay(bag, Path(td) / f"c{seed}.json")
            e, e0 = r["error"], r["initial_error"]
            rows.append({"seed": seed, "initial_error": e0, "error": e, "wall_s": round(wall, 1),
                         "accepted": sum(g["accepted"] for g in r["gate"]),
                         "never_worse": all(abs(e[k]) <= abs(e0[k]) + 1e-9 for k in ("fx_pct", "cx_px", "cy_px"))})
            print(json.dumps(rows[-1]), flush=True)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    doc = {"commit": commit, "command": "python bench/bench_corner_realism.py " + " ".join(sys.argv[1:]),
           "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "machine": cpu_model(),
           "loadavg": os.getloadavg(), "synth": " ".join(SYNTH),
           # session 7, with the cross-axis rule on and session 7's front end (same bags, seeds 5-7): cy 4.3 /
           # 6.6 px worse than the nominal. It was off from then until session 34.
           "before_cross_axis_off": {"5": {"fx_pct": -2.19, "cx_px": 0.10, "cy_px": -2.73},
                                     "6": {"fx_pct": 0.98, "cx_px": 4.51, "cy_px": 4.28},
                                     "7": {"fx_pct": 2.43, "cx_px": -0.17, "cy_px": 6.64}},
           "rows": rows}
    Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

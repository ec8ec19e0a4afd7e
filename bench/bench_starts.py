"""Start-independence and wall time, selfcal (default window estimator) beside COLMAP on the same frames.

One synthetic bag at KITTI's 1242x375 (`turns`, 60 frames; or `--motion corner`, one 98 deg turn like a real
intersection), replayed from four nominals: 0.85, 0.9, 1.1 and 1.2 x the
true focal, with the principal point 10-20 px off. COLMAP (bench/colmap.py: PINHOLE, incremental mapping,
refine all) runs on the same decoded frames from the same nominal. Per start: the published error, the spread of
the four published K, the stream and wall time of the first accepted K (and its error), and the wall times of both
(one run, one machine; the ratios are selfcal's whole replay, and its time to the first accept, over COLMAP's
whole run). Writes bench/results/starts.json with the commit, command, date, machine and load.

    python bench/bench_starts.py [--seed 21] [--frames 60] [--motion turns] [--no-colmap] [--out FILE]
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

import numpy as np

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
sys.path.insert(0, str(REPO / "bench"))
from colmap import KEYS, run_colmap  # noqa: E402
from measure import cpu_model  # noqa: E402

STARTS = ((0.85, 20.0, -10.0), (0.9, -15.0, 8.0), (1.1, 12.0, 4.0), (1.2, -20.0, -5.0))   # (f scale, dcx, dcy)


def _bag(seq, K_nominal: np.ndarray, path: Path) -> Path:
    from selfcal_ros.data.synthetic import write_bag

    seq.K_nominal = K_nominal
    return write_bag(seq, path, overwrite=True)


def _replay(bag: Path, report: Path, params: str | None = "synthetic.yaml",
            wrapper: Path | None = None) -> tuple[dict, float]:
    """`selfcal replay` of `bag` with launch_configs/`params` (None: the default parameters) -> (its report, wall
    seconds). wrapper: a bench script that stands in for `selfcal` (bench/hold_k2.py)."""
    t0 = time.perf_counter()
    given = [] if params is None else ["--params", str(REPO / "launch_configs" / params)]
    selfcal = [str(BIN / "selfcal")] if wrapper is None else [sys.executable, str(wrapper)]
    out = subprocess.run([*selfcal, "replay", str(bag), "--report", str(report), "-q", "--device", "cpu",
                          *given], capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-2000:])
    return json.loads(report.read_text()), time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=21)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--motion", default="turns", help="synthetic motion: turns (S-curves) or corner (one 98 deg turn)")
    ap.add_argument("--no-colmap", action="store_true")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "starts.json"))
    args = ap.parse_args()
    from selfcal_ros.data.synthetic import generate

    seq = generate(args.motion, args.frames, args.seed, 1242, 375)
    K = seq.K
    truth = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
    rows = []
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        for s, dcx, dcy in STARTS:
            Kn = K.copy()
            Kn[0, 0] *= s
            Kn[1, 1] *= s
            Kn[0, 2] += dcx
            Kn[1, 2] += dcy
            bag = _bag(seq, Kn, tmp / f"start_{s}.mcap")
            r, wall = _replay(bag, tmp / f"start_{s}.json")
            accepted = [g for g in r["gate"] if g["accepted"]]
            first = accepted[0] if accepted else None
            first_pub = r["published"][1] if len(r["published"]) > 1 else None     # [0] is the nominal
            row = {"start": {"f_scale": s, "dcx_px": dcx, "dcy_px": dcy}, "selfcal": {
                "error": r["error"], "final": r["final"], "accepted": len(accepted), "wall_s": round(wall, 1),
                "first_accept_stream_s": round(first["t"], 2) if first else None,
                # wall time from the replay's start (bag reading and model load included) to the first accept
                "first_accept_wall_s": round(first["wall_s"], 2) if first else None,
                "first_accept_error": ({"fx_pct": 100 * (first_pub["fx"] / truth["fx"] - 1),
                                        "cx_px": first_pub["cx"] - truth["cx"], "cy_px": first_pub["cy"] - truth["cy"]}
                                       if first_pub else None)}}
            if not args.no_colmap:
                nominal = {"fx": Kn[0, 0], "fy": Kn[1, 1], "cx": Kn[0, 2], "cy": Kn[1, 2]}
                c = run_colmap(seq.images, nominal, truth, tmp / f"colmap_{s}", timeout_s=600.0, threads=2)
                row["colmap"] = {"error": c.get("error"), "wall_s": round(c.get("wall_s", float("nan")), 1),
                                 "produced_calibration": c.get("produced_calibration")}
                row["wall_ratio_selfcal_over_colmap"] = round(wall / c["wall_s"], 2) if c.get("wall_s") else None
                # the ratio: wall time to the first confident (accepted) K over COLMAP's whole run
                row["first_accept_ratio_over_colmap"] = (round(first["wall_s"] / c["wall_s"], 3)
                                                         if first and c.get("wall_s") else None)
            print(json.dumps(row), flush=True)
            rows.append(row)
    finals = [r["selfcal"]["final"] for r in rows]
    spread = {k: float(max(f[k] for f in finals) - min(f[k] for f in finals)) for k in KEYS}
    spread["fx_pct"] = 100.0 * spread["fx"] / truth["fx"]
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    doc = {"commit": commit, "command": "python bench/bench_starts.py " + " ".join(sys.argv[1:]),
           "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "machine": cpu_model(),
           "loadavg": os.getloadavg(), "seed": args.seed, "motion": args.motion, "frames": args.frames,
           "size": [1242, 375],
           "truth": truth, "published_spread": spread, "rows": rows}
    Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    print(json.dumps({"published_spread": spread}))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The held-back clip's path, end to end, on synthetic stand-ins: a KITTI odometry sequence folder (grey image_0,
calib.txt, times.txt; 1241x376, K of odometry sequences 00-02) of one 98 deg turn in 51 frames, with 3 moving cars,
sensor noise (2 grey levels) and a drifting exposure (+-20 %), converted by `selfcal kitti2bag --camera 0` with each
start of bench_starts as the nominal, and replayed by `selfcal replay` with the default parameters (no --params).

Why: that is how the real turning clip that measures this project is replayed (issue 15: "selfcal replay, default
parameters"). The other benches replay rgb8 bags written by `selfcal synth` with launch_configs/synthetic.yaml.

Per seed and start: the published error, the accepts, the stream time of the first accept, the wall time; per seed
the spread of the four published K. Two replays run at a time (each its own process), so wall times are under that
load. Writes bench/results/odometry_turn.json with the commit, command, date, machine and load.

    python bench/bench_odometry_turn.py [--seeds 31 32 33 34] [--out FILE] [--monitor RULE]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
sys.path.insert(0, str(REPO / "bench"))
from bench_starts import STARTS, _replay  # noqa: E402
from measure import write_results  # noqa: E402

SIZE = (1241, 376)
K_ODOMETRY = {"fx": 718.856, "fy": 718.856, "cx": 607.1928, "cy": 185.2157}   # calib.txt P0 of sequences 00-02
REALISM = {"movers": 3, "noise": 2.0, "exposure": 0.2}


def write_sequence(seed: int, root: Path) -> tuple[Path, np.ndarray]:
    """Render the corner and write it as <root>/sequences/00 -> (the sequence folder, the true K (3, 3))."""
    from selfcal_ros.data.synthetic import generate

    seq = generate("corner", 51, seed, *SIZE, **K_ODOMETRY, **REALISM)
    d = root / "sequences" / "00"
    (d / "image_0").mkdir(parents=True, exist_ok=True)
    for i, im in enumerate(seq.images):
        cv2.imwrite(str(d / "image_0" / f"{i:06d}.png"), cv2.cvtColor(im, cv2.COLOR_RGB2GRAY))
    P = " ".join(f"{v:.12e}" for v in np.hstack([seq.K, np.zeros((3, 1))]).ravel())
    (d / "calib.txt").write_text("".join(f"P{n}: {P}\n" for n in range(4)))
    (d / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(len(seq.images))))
    return d, seq.K


def replay_start(seq_dir: Path, K: np.ndarray, start: tuple[float, float, float], work: Path) -> dict:
    """kitti2bag with this start as the nominal, then a default-parameter replay -> the row."""
    s, dcx, dcy = start
    bag, report = work / f"start_{s}.mcap", work / f"start_{s}.json"
    nominal = [K[0, 0] * s, K[1, 1] * s, K[0, 2] + dcx, K[1, 2] + dcy]
    conv = subprocess.run([str(BIN / "selfcal"), "kitti2bag", str(seq_dir), str(bag), "--camera", "0",
                           "--nominal-k", *map(str, nominal), "--overwrite"], capture_output=True, text=True)
    if conv.returncode != 0:
        raise RuntimeError(conv.stderr[-2000:])
    r, wall = _replay(bag, report, params=None)
    accepted = [g for g in r["gate"] if g["accepted"]]
    e, e0 = r["error"], r["initial_error"]
    return {"start": {"f_scale": s, "dcx_px": dcx, "dcy_px": dcy},
            "error": {k: round(v, 3) for k, v in e.items()}, "final": r["final"], "accepted": len(accepted),
            "first_accept_stream_s": round(accepted[0]["t"], 2) if accepted else None,
            "first_accept_wall_s": round(accepted[0]["wall_s"], 2) if accepted else None,
            "wall_s": round(wall, 1), "image_size": r["image_size"],
            "never_worse": all(abs(e[k]) <= abs(e0[k]) + 1e-9 for k in ("fx_pct", "cx_px", "cy_px"))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[31, 32, 33, 34])
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "odometry_turn.json"))
    ap.add_argument("--monitor", default=None, metavar="RULE",
                    help="replay with this feature-monitoring rule (bench/monitor_rules.py), for screens")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as td, ThreadPoolExecutor(2) as pool:
        if args.monitor:
            import bench_starts
            from monitor_rules import write_wrapper

            global BIN
            BIN = bench_starts.BIN = write_wrapper(args.monitor, Path(td) / "bin").parent
        for seed in args.seeds:
            work = Path(td) / f"seed{seed}"
            seq_dir, K = write_sequence(seed, work)
            for row in pool.map(lambda st: replay_start(seq_dir, K, st, work), STARTS):
                rows.append({"seed": seed, **row})
                print(json.dumps(rows[-1]), flush=True)
    per_seed = {}
    for seed in args.seeds:
        finals = [r["final"] for r in rows if r["seed"] == seed]
        per_seed[str(seed)] = {
            "fx_spread_pct": round(100 * (max(f["fx"] for f in finals) - min(f["fx"] for f in finals))
                                   / K_ODOMETRY["fx"], 3),
            "cx_spread_px": round(max(f["cx"] for f in finals) - min(f["cx"] for f in finals), 2)}
    fx = [abs(r["error"]["fx_pct"]) for r in rows]
    write_results(args.out, "bench/bench_odometry_turn.py", size=list(SIZE), truth=K_ODOMETRY, realism=REALISM,
                  summary={"median_abs_fx_pct": round(float(np.median(fx)), 3), "max_abs_fx_pct": round(max(fx), 3),
                           "within_1pct": sum(v <= 1.0 for v in fx), "runs": len(fx),
                           "never_worse": all(r["never_worse"] for r in rows), "per_seed": per_seed},
                  rows=rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The window estimator beside the per-triplet bundle estimator, on the same bags: synthetic turns (seeds beyond the
tests'), 15 % wrong nominal, 60 frames, 640x192 and 1242x375; and the shared real KITTI frames from a 10 % wrong
nominal (three seeds: both signs).

Per run: final error against the truth, accepts, whether any published K had a parameter worse than the nominal,
wall time, and (window) ms per keyframe from the round log. Writes bench/results/window.json with the commit,
command, date, machine and load average.

    python bench/bench_window.py [--seeds 0 1 2 11 12 13] [--big-seeds 21 22] [--estimators bundle window]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
sys.path.insert(0, str(REPO / "bench"))
from measure import write_results  # noqa: E402

KITTI = REPO.parent / "shared" / "data" / "kitti_raw_2011_09_26_sfnd78" / "2011_09_26" / "2011_09_26_drive_sfnd_sync"


def _cli(*args: str) -> None:
    out = subprocess.run([str(BIN / "selfcal"), *args], capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-2000:])


def _params(tmp: Path, base: str, estimator: str) -> Path:
    doc = yaml.safe_load((REPO / "launch_configs" / base).read_text())
    doc["recalibrator"]["ros__parameters"]["estimator"] = estimator
    out = tmp / f"{estimator}_{base}"
    out.write_text(yaml.safe_dump(doc))
    return out


def _worse(r: dict) -> list[str]:
    """Parameters of any published K further from the truth than the nominal's."""
    truth, nom = r["truth"], r["initial"]
    bad = set()
    for p in r["published"]:
        for n in ("fx", "fy"):
            if abs(p[n] / truth[n] - 1) > abs(nom[n] / truth[n] - 1) + 5e-4:
                bad.add(n)
        for n in ("cx", "cy"):
            if abs(p[n] - truth[n]) > abs(nom[n] - truth[n]) + 0.05:
                bad.add(n)
    return sorted(bad)


def _replay(bag: Path, params: Path, tmp: Path) -> dict:
    report = tmp / f"{bag.stem}_{params.stem}.json"
    t0 = time.perf_counter()
    _cli("replay", str(bag), "--report", str(report), "-q", "--device", "cpu", "--params", str(params))
    r = json.loads(report.read_text())
    ms = [g["excitation"].get("ms_per_keyframe") for g in r["gate"] if g.get("excitation")]
    ms = [m for m in ms if m is not None]
    return {"error": r["error"], "initial_error": r.get("initial_error"), "accepted": sum(g["accepted"] for g in r["gate"]),
            "rounds": len(r["gate"]), "worse_than_nominal": _worse(r), "wall_s": round(time.perf_counter() - t0, 1),
            "ms_per_keyframe_median": float(np.median(ms)) if ms else None,
            "ms_per_keyframe_p95": float(np.percentile(ms, 95)) if ms else None,
            "last_reason": r["gate"][-1]["reason"] if r["gate"] else r.get("reason")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 11, 12, 13])
    ap.add_argument("--big-seeds", type=int, nargs="*", default=[21, 22],
                    help="seeds of 1242x375 turns bags (KITTI's size), 15 %% nominal")
    ap.add_argument("--estimators", nargs="+", default=["bundle", "window"])
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "window.json"))
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        bags = []
        for s in args.seeds:
            bag = tmp / f"turns_s{s}.mcap"
            _cli("synth", str(bag), "--motion", "turns", "--frames", "60", "--nominal-error", "0.15", "--seed", str(s))
            bags.append((f"turns seed {s}", bag, "synthetic.yaml"))
        for s in args.big_seeds:
            bag = tmp / f"turns_big_s{s}.mcap"
            _cli("synth", str(bag), "--motion", "turns", "--frames", "60", "--nominal-error", "0.15", "--seed", str(s),
                 "--width", "1242", "--height", "375")
            bags.append((f"turns 1242x375 seed {s}", bag, "synthetic.yaml"))
        if KITTI.is_dir():
            for seed in ("0", "1", "2"):            # the seed picks the signs of the 10 % error
                bag = tmp / f"kitti78_{seed}.mcap"
                _cli("kitti2bag", str(KITTI), str(bag), "--nominal-error", "0.1", "--seed", seed)
                bags.append((f"kitti 78 real, 10 %, seed {seed}", bag, "kitti.yaml"))
        for name, bag, base in bags:
            for est in args.estimators:
                row = {"bag": name, "estimator": est, **_replay(bag, _params(tmp, base, est), tmp)}
                print(json.dumps(row), flush=True)
                rows.append(row)
    write_results(args.out, "bench/bench_window.py", rows=rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

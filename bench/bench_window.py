"""The window estimator beside the per-triplet bundle estimator, on the same bags: synthetic turns (seeds beyond the
tests'), 15 % wrong nominal, 60 frames, 640x192 and 1242x375; and the shared real KITTI frames from a 10 % wrong
nominal (three seeds: both signs). Then fifteen more 640x192 seeds through the window estimator alone, so that
issue 15's 640 bars (fx within 0.5 %, cx within 2 px) are counted over 21 seeds, not six.

Per run: final error against the truth, accepts, whether any published K had a parameter worse than the nominal,
wall time, and (window) ms per keyframe from the round log, the last round's (inflated) focal 1-sigma and the
error in those sigmas. Writes bench/results/window.json with the commit, command, date, machine and load average,
and a summary of the 640x192 window runs.

    python bench/bench_window.py [--seeds 0 1 2 11 12 13] [--big-seeds 21 22] [--fresh-seeds 3 4 ...]
                                 [--estimators bundle window]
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
from measure import last_sigma_fx_pct, write_results  # noqa: E402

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
    sigma = last_sigma_fx_pct(r)
    return {"error": r["error"], "initial_error": r.get("initial_error"), "accepted": sum(g["accepted"] for g in r["gate"]),
            "rounds": len(r["gate"]), "worse_than_nominal": _worse(r), "wall_s": round(time.perf_counter() - t0, 1),
            "ms_per_keyframe_median": float(np.median(ms)) if ms else None,
            "ms_per_keyframe_p95": float(np.percentile(ms, 95)) if ms else None,
            "sigma_fx_pct": sigma, "z_fx": r["error"]["fx_pct"] / sigma if sigma else None,
            "last_reason": r["gate"][-1]["reason"] if r["gate"] else r.get("reason")}


def _flipped_bag(seed: int, bag: Path) -> None:
    """`selfcal synth --motion turns --frames 60 --nominal-error 0.15 --seed SEED`, but the nominal's focal error
    of the other sign (the principal point's as it was): is the error the frames' or the start's?"""
    from selfcal_ros.data.synthetic import generate, write_bag

    seq = generate("turns", 60, seed, 640, 192, nominal_error=0.15)
    for i in (0, 1):
        seq.K_nominal[i, i] = seq.K[i, i] * (2.0 - seq.K_nominal[i, i] / seq.K[i, i])
    write_bag(seq, bag, overwrite=True)


def summary_640(rows: list[dict]) -> dict:
    """Issue 15's 640x192 bars over every 640 seed the window estimator ran: how many hold, the median and worst
    |fx|, and the rms of the focal error in the estimator's own (inflated) sigmas (1 when the sigma is honest)."""
    w = [r for r in rows if r["estimator"] == "window" and r["bag"].startswith("turns seed")]
    if not w:
        return {}
    fx = np.array([abs(r["error"]["fx_pct"]) for r in w])
    cx = np.array([abs(r["error"]["cx_px"]) for r in w])
    z = np.array([r["z_fx"] for r in w if r["z_fx"] is not None])
    return {"seeds": len(w), "fx_within_0.5_pct": int((fx <= 0.5).sum()), "cx_within_2_px": int((cx <= 2.0).sum()),
            "median_abs_fx_pct": float(np.median(fx)), "max_abs_fx_pct": float(fx.max()),
            "mean_fx_pct": float(np.mean([r["error"]["fx_pct"] for r in w])),
            "median_sigma_fx_pct": float(np.median([r["sigma_fx_pct"] for r in w if r["sigma_fx_pct"]])),
            "rms_z_fx": float(np.sqrt(np.mean(z ** 2))) if len(z) else None,
            "worse_than_nominal": sum(bool(r["worse_than_nominal"]) for r in w)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2, 11, 12, 13])
    ap.add_argument("--big-seeds", type=int, nargs="*", default=[21, 22],
                    help="seeds of 1242x375 turns bags (KITTI's size), 15 %% nominal")
    ap.add_argument("--fresh-seeds", type=int, nargs="*", default=[3, 4, 5, 6, 7, 8, 9, 10, 14, 15, 16, 17, 18, 19, 20],
                    help="more 640x192 seeds, window estimator only")
    ap.add_argument("--flip-focal", action="store_true",
                    help="640x192 bags with the nominal focal error's sign flipped (the principal point's kept)")
    ap.add_argument("--no-kitti", action="store_true", help="leave out the shared real KITTI frames")
    ap.add_argument("--estimators", nargs="+", default=["bundle", "window"])
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "window.json"))
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        bags = []
        for s in [*args.seeds, *args.fresh_seeds]:
            bag = tmp / f"turns_s{s}.mcap"
            if args.flip_focal:
                _flipped_bag(s, bag)
            else:
                _cli("synth", str(bag), "--motion", "turns", "--frames", "60", "--nominal-error", "0.15", "--seed",
                     str(s))
            name = f"turns seed {s}" + (", focal error flipped" if args.flip_focal else "")
            bags.append((name, bag, "synthetic.yaml", args.estimators if s in args.seeds else ["window"]))
        for s in args.big_seeds:
            bag = tmp / f"turns_big_s{s}.mcap"
            _cli("synth", str(bag), "--motion", "turns", "--frames", "60", "--nominal-error", "0.15", "--seed", str(s),
                 "--width", "1242", "--height", "375")
            bags.append((f"turns 1242x375 seed {s}", bag, "synthetic.yaml", args.estimators))
        if KITTI.is_dir() and not args.no_kitti:
            for seed in ("0", "1", "2"):            # the seed picks the signs of the 10 % error
                bag = tmp / f"kitti78_{seed}.mcap"
                _cli("kitti2bag", str(KITTI), str(bag), "--nominal-error", "0.1", "--seed", seed)
                bags.append((f"kitti 78 real, 10 %, seed {seed}", bag, "kitti.yaml", args.estimators))
        for name, bag, base, estimators in bags:
            for est in estimators:
                row = {"bag": name, "estimator": est, **_replay(bag, _params(tmp, base, est), tmp)}
                print(json.dumps(row), flush=True)
                rows.append(row)
    write_results(args.out, "bench/bench_window.py", summary_640=summary_640(rows), rows=rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The gate's departure rule, measured: replays from the true K (a good nominal must stay) and from a wrong one
(it must still be corrected), with the gate's settings as given (each variant a JSON dict of node parameters).

Cases (synthetic turns, 60 frames): from the truth, seeds 13, 5, 6 at 640x192, 21, 22 at 1242x375 and seed 1
through a k1 -0.28 lens (D held); from a wrong nominal, seeds 0, 1, 2, 13, 5, 6, 7 at 640x192 (15 %), 21, 23 at
1242x375 (10 %, principal point 12 / 3.5 px off) and seeds 1-4 through the lens (focal 15 %, pp true). Per run:
final error, accepts, and the parameters of any published K further from the truth than the nominal's. Two runs
at a time (the 2 cores). Writes bench/results/gate.json with the commit, command, date, machine and load.

    python bench/bench_gate.py '{}' '{"departure_sigmas": 1.0, "min_departure_gain": 0.0}' [--cases truth|off|all]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
sys.path.insert(0, str(REPO / "bench"))
from bench_window import _worse  # noqa: E402
from measure import run_pool, write_results  # noqa: E402

LENS = (-0.28, 0.07, 0.0, 0.0, 0.0)
TRUTH = [("turns", s, 640, 192, False) for s in (13, 5, 6)] + [("turns", s, 1242, 375, False) for s in (21, 22)] \
    + [("lens", 1, 640, 192, True)]
OFF = [("turns", s, 640, 192, False, 0.15) for s in (0, 1, 2, 13, 5, 6, 7)] \
    + [("turns", s, 1242, 375, False, 0.10) for s in (21, 23)] + [("lens", s, 640, 192, True, 0.15) for s in (1, 2, 3, 4)]


def _case(spec: tuple) -> dict:
    """(label, seed, width, height, lens, nominal error, parameter overrides) -> one replay's row."""
    label, seed, w, h, lens, err, over = spec
    from selfcal_ros.core.cameras.distorted import LensDistortion
    from selfcal_ros.data.synthetic import generate, write_bag

    d = LensDistortion("plumb_bob", LENS) if lens else None
    # the lens cases keep the true principal point (bench_distortion's nominal); the others perturb_K's
    seq = generate("turns", 60, seed, w, h, distortion=d, nominal_error=0.0 if lens else err)
    if lens:
        seq.K_nominal = seq.K.copy()
        seq.K_nominal[0, 0] *= 1 + err
        seq.K_nominal[1, 1] *= 1 + err
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        bag = write_bag(seq, tmp / "b.mcap")
        doc = yaml.safe_load((REPO / "launch_configs" / "synthetic.yaml").read_text())
        doc["recalibrator"]["ros__parameters"].update(over)
        (tmp / "p.yaml").write_text(yaml.safe_dump(doc))
        t0 = time.perf_counter()
        out = subprocess.run([str(BIN / "selfcal"), "replay", str(bag), "--report", str(tmp / "r.json"), "-q",
                              "--device", "cpu", "--params", str(tmp / "p.yaml")], capture_output=True, text=True)
        if out.returncode != 0:
            return {"case": label, "seed": seed, "size": [w, h], "params": over, "failed": out.stderr[-500:]}
        r = json.loads((tmp / "r.json").read_text())
    keys = ("fx_pct", "cx_px", "cy_px")
    return {"case": label, "seed": seed, "size": [w, h], "nominal_error": err, "params": over,
            "error": {k: round(r["error"][k], 3) for k in keys},
            "initial_error": {k: round(r["initial_error"][k], 3) for k in keys},
            "accepted": sum(g["accepted"] for g in r["gate"]), "worse_than_nominal": _worse(r),
            "wall_s": round(time.perf_counter() - t0, 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("variants", nargs="+", help="JSON dicts of node parameters over launch_configs/synthetic.yaml")
    ap.add_argument("--cases", choices=("truth", "off", "all"), default="all")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "gate.json"))
    a = ap.parse_args()
    specs = []
    for over in map(json.loads, a.variants):
        if a.cases in ("truth", "all"):
            specs += [(f"truth {m}", s, w, h, lens, 0.0, over) for m, s, w, h, lens in TRUTH]
        if a.cases in ("off", "all"):
            specs += [(f"{round(100 * e)}% {m}", s, w, h, lens, e, over) for m, s, w, h, lens, e in OFF]
    rows = run_pool(_case, specs)
    write_results(a.out, "bench/bench_gate.py", rows=rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

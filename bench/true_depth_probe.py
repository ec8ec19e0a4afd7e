"""The learned path with the generator's true depth in place of the depth net's: is the learned focal's error the
depth net's? A probe (the package is not changed): it replays synthetic turns through `selfcal_ros.replay.replay`
with the calibrator's `add_frame` handed each frame's true z-depth (the known-depth path of the calibrator, as in
tests), and once without, and records the learned and the geometric focal error of each.

    python bench/true_depth_probe.py [--seeds 0 1 5 6 8] [--out bench/results/history/FILE.json]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
from measure import run_pool, write_results  # noqa: E402
from synthetic_replay import replay_synthetic  # noqa: E402


def _case(spec: tuple[int, bool]) -> dict:
    """(seed, true depth?) -> the replay's final learned and geometric focal errors (%)."""
    seed, true_depth = spec
    import torch

    from selfcal_ros.data.synthetic import generate

    torch.set_num_threads(1)
    seq = generate("turns", 60, seed, 640, 192, nominal_error=0.15)

    def with_depth(cal):
        add, count = cal.add_frame, iter(range(len(seq.depth)))
        cal.add_frame = lambda stamp, image, **kw: add(stamp, image, **{**kw, "depth": seq.depth[next(count)]})
        return cal

    r = replay_synthetic(seq, with_depth if true_depth else None)
    fx = r["truth"]["fx"]
    learned = [g["learned"]["fx"] for g in r["gate"] if g["learned"] is not None]
    return {"seed": seed, "true_depth": true_depth, "error": {k: round(r["error"][k], 3) for k in ("fx_pct", "cx_px")},
            "learned_fx_pct": round(100 * (learned[-1] / fx - 1), 3) if learned else None,
            "geometric_fx_pct": round(100 * (r["gate"][-1]["candidate"]["fx"] / fx - 1), 3) if r["gate"] else None,
            "learned_series_pct": [round(100 * (v / fx - 1), 2) for v in learned]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 5, 6, 8])
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "history" / "true_depth_probe.json"))
    a = ap.parse_args()
    rows = run_pool(_case, [(s, t) for s in a.seeds for t in (False, True)], hide=("learned_series_pct",))
    write_results(a.out, "bench/true_depth_probe.py", rows=rows)
    print(json.dumps([(r["seed"], r["true_depth"], r["learned_fx_pct"], r["geometric_fx_pct"]) for r in rows]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

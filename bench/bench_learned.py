"""The learned path measured: the learned K (IntrinsicNet, online) against the geometric K (window bundle) over
stream time, the disagreement rule's holds, and what the learned steps cost, on synthetic turns (60 frames,
640x192, 15 % wrong nominal), each seed with the learned path on and off in one run; plus the bundled model with
its pose net's yaw sign flipped (the disagreement rule must hold). Two replays at a time (the 2 cores).

    python bench/bench_learned.py [--seeds 0 1 2 3 4] [--out bench/results/learned.json]
    python bench/bench_learned.py --seeds 5 6 --on-only --set corner_weight=1.0 --out FILE   # a screen

Writes the commit, command, date, machine and load, and per run: the final error, the learned and the geometric
focal error per round (t, %), the rounds held for a disagreement, accepts, network steps and wall time.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
from measure import run_pool, write_results  # noqa: E402


def _flipped_model(path: Path) -> Path:
    """The bundled model with the pose decoder's yaw output negated."""
    import torch

    from selfcal_ros.assets_path import default_model_path
    from selfcal_ros.core.model import SelfCalModel

    model = SelfCalModel.load_checkpoint(default_model_path())
    with torch.no_grad():
        model.pose_net.decoder.pose2.weight[1].neg_()
        model.pose_net.decoder.pose2.bias[1].neg_()
    model.save_checkpoint(path, half=True)
    return path


def _case(spec: tuple) -> dict:
    """(label, seed, parameter overrides, flip the yaw?) -> one replay's row."""
    label, seed, over, flip = spec
    import torch

    from selfcal_ros.data.synthetic import generate, write_bag
    from selfcal_ros.params import defaults
    from selfcal_ros.replay import replay

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        bag = write_bag(generate("turns", 60, seed, 640, 192, nominal_error=0.15), tmp / "b.mcap")
        doc = yaml.safe_load((REPO / "launch_configs" / "synthetic.yaml").read_text())["recalibrator"]
        params = {**defaults(), **doc["ros__parameters"], **over, "device": "cpu"}
        if flip:
            params["model_path"] = str(_flipped_model(tmp / "flipped.pt"))
        t0 = time.perf_counter()
        r = replay(bag, params)
        wall = time.perf_counter() - t0
    fx = r["truth"]["fx"]
    series = [{"t": round(g["t"], 2), "geometric_fx_pct": round(100 * (g["candidate"]["fx"] / fx - 1), 3),
               "learned_fx_pct": None if g["learned"] is None else round(100 * (g["learned"]["fx"] / fx - 1), 3),
               "code": g["code"]} for g in r["gate"]]
    last = next((s for s in reversed(series) if s["learned_fx_pct"] is not None), None)
    return {"case": label, "seed": seed, "params": over, "flipped_yaw": flip,
            "error": {k: round(r["error"][k], 3) for k in ("fx_pct", "cx_px", "cy_px")},
            "learned_fx_pct": None if last is None else last["learned_fx_pct"],
            "geometric_fx_pct": series[-1]["geometric_fx_pct"] if series else None,
            "accepted": sum(g["accepted"] for g in r["gate"]),
            "disagreement_holds": sum(s["code"] == "disagreement" for s in series),
            "net_steps": r["net_steps"], "rounds": r["rounds"], "wall_s": round(wall, 1), "series": series}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="a node parameter for every run (YAML value), e.g. corner_weight=1.0")
    ap.add_argument("--on-only", action="store_true",
                    help="only the learned-path-on runs (the published K does not depend on it): no summary ratios")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "learned.json"))
    a = ap.parse_args()
    try:
        extra = {k: yaml.safe_load(v) for k, v in (item.split("=", 1) for item in a.set)}
    except ValueError:
        ap.error("--set takes NAME=VALUE")
    specs = [(f"{'on' if on else 'off'} seed {s}", s, {**extra, "learn_online": on}, False) for s in a.seeds
             for on in ((True,) if a.on_only else (True, False))]
    if not a.on_only:
        specs.append(("flipped yaw seed 0", 0, extra, True))
    rows = run_pool(_case, specs, hide=("series",))
    on = [r for r in rows if r["params"].get("learn_online") and not r["flipped_yaw"]]
    summary = {
        "median_abs_learned_fx_pct": statistics.median(abs(r["learned_fx_pct"]) for r in on),
        "max_abs_learned_fx_pct": max(abs(r["learned_fx_pct"]) for r in on),
        "median_abs_learned_minus_geometric_pct": statistics.median(
            abs(r["learned_fx_pct"] - r["geometric_fx_pct"]) for r in on)}
    if a.on_only:
        summary["set"] = extra
    else:
        off = {r["seed"]: r for r in rows if r["params"].get("learn_online") is False}
        summary.update({
            "median_wall_ratio_on_off": statistics.median(r["wall_s"] / off[r["seed"]]["wall_s"] for r in on),
            "disagreement_holds_without_a_fault": sum(r["disagreement_holds"] for r in on),
            "final_fx_pct_on_off": {r["seed"]: [r["error"]["fx_pct"], off[r["seed"]]["error"]["fx_pct"]]
                                    for r in on}})
    print(json.dumps(summary))
    write_results(a.out, "bench/bench_learned.py", summary=summary, rows=rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The behaviour check of a refactor: the same bags replayed through two source trees, compared round by round.

Bags (made once, with the tree given first): synthetic turns seeds 0-2 (60 frames, 15 % wrong focal,
launch_configs/synthetic.yaml), the fisheye DS bag (24 frames 320x240, 10 %, fisheye.yaml at net 128x96) and a
photometric-estimator bag (turns seed 0, 30 frames). Each tree replays them with `PYTHONPATH=<tree>`, two at a
time; then every round's candidate, hold code and learned focal, and the final K, are compared.

    git worktree add /tmp/before <rev>
    python bench/replay_check.py /tmp/before . --work /tmp/check
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BAGS = {   # name -> (synth arguments, params file or edits of one, extra replay arguments)
    "turns seed 0": (["--motion", "turns", "--frames", "60", "--seed", "0", "--nominal-error", "0.15"],
                     "synthetic.yaml", {}, []),
    "turns seed 1": (["--motion", "turns", "--frames", "60", "--seed", "1", "--nominal-error", "0.15"],
                     "synthetic.yaml", {}, []),
    "turns seed 2": (["--motion", "turns", "--frames", "60", "--seed", "2", "--nominal-error", "0.15"],
                     "synthetic.yaml", {}, []),
    "fisheye ds": (["--camera-model", "ds", "--frames", "24", "--width", "320", "--height", "240",
                    "--nominal-error", "0.1"], "fisheye.yaml", {"net_width": "128", "net_height": "96"},
                   ["--camera-model", "ds"]),
    "photometric seed 0": (["--motion", "turns", "--frames", "30", "--seed", "0", "--nominal-error", "0.15"],
                           "synthetic.yaml", {"estimator": "photometric"}, []),
}


def _slug(name: str) -> str:
    return name.replace(" ", "_")


def _params(work: Path, base: str, edits: dict[str, str]) -> Path:
    """launch_configs/<base> with `key: value` lines replaced (the files are flat ros__parameters blocks)."""
    lines = (REPO / "launch_configs" / base).read_text().splitlines()
    for key, value in edits.items():
        lines = [f"    {key}: {value}" if line.strip().startswith(f"{key}:") else line for line in lines]
    out = work / f"{Path(base).stem}_{'_'.join(f'{k}-{v}' for k, v in edits.items()) or 'as_is'}.yaml"
    out.write_text("\n".join(lines) + "\n")
    return out


def _run(tree: Path, args: list[str]) -> None:
    env = {**os.environ, "PYTHONPATH": str(tree), "HOME": os.environ.get("HOME", "/root")}
    subprocess.run([sys.executable, "-m", "selfcal_ros.cli", *args], cwd=tree, env=env, check=True,
                   stdout=subprocess.DEVNULL)


def replay_all(tree: Path, work: Path, label: str) -> Path:
    out = work / label
    out.mkdir(parents=True, exist_ok=True)
    jobs = []
    for name, (synth, base, edits, extra) in BAGS.items():
        bag = work / "bags" / f"{_slug(name)}.mcap"
        if not bag.exists():
            _run(tree, ["synth", *synth, str(bag)])
        jobs.append(["replay", str(bag), "--report", str(out / f"{_slug(name)}.json"), "--params",
                     str(_params(work, base, edits)), "-q", *extra])
    with ThreadPoolExecutor(2) as pool:
        list(pool.map(lambda a: _run(tree, a), jobs))
    return out


def compare(a: Path, b: Path) -> list[dict]:
    rows = []
    for name in BAGS:
        A, B = (json.loads((d / f"{_slug(name)}.json").read_text()) for d in (a, b))
        ga, gb = A["gate"], B["gate"]
        same = len(ga) == len(gb) and all(x["candidate"] == y["candidate"] and x["code"] == y["code"]
                                          for x, y in zip(ga, gb))
        learned = [abs(x["learned"]["fx"] / y["learned"]["fx"] - 1) for x, y in zip(ga, gb)
                   if x.get("learned") and y.get("learned")]
        rows.append({"bag": name, "rounds": [len(ga), len(gb)], "identical_candidates_and_codes": same,
                     "learned_fx_max_rel_diff": max(learned) if learned else None,
                     "steps": [A["steps"], B["steps"]], "error_a": A["error"], "error_b": B["error"]})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path, help="source tree of the reference (e.g. a git worktree)")
    ap.add_argument("after", type=Path, help="source tree of the change")
    ap.add_argument("--work", type=Path, default=Path("/tmp/replay_check"))
    a = ap.parse_args()
    (a.work / "bags").mkdir(parents=True, exist_ok=True)
    rows = compare(replay_all(a.before.resolve(), a.work, "before"), replay_all(a.after.resolve(), a.work, "after"))
    for r in rows:
        ea, eb = r["error_a"], r["error_b"]
        print(f"{r['bag']:20s} identical {r['identical_candidates_and_codes']!s:5s} learned fx diff "
              f"{r['learned_fx_max_rel_diff']} | fx {ea['fx_pct']:+.3f} -> {eb['fx_pct']:+.3f} %, "
              f"cx {ea['cx_px']:+.2f} -> {eb['cx_px']:+.2f}, cy {ea['cy_px']:+.2f} -> {eb['cy_px']:+.2f} px")
    (a.work / "compare.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

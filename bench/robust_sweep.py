"""The window's robust loss over many cases (issue 15): each variant through `window_probe.py` (the window alone,
no gate) on turns at 640x192 and 1242x375, bench_odometry_turn's stand-ins, corners with movers, noise and exposure,
a plumb_bob lens held at the truth, and four starts of the start-independence test -> the final candidate's fx, cx.

    python bench/robust_sweep.py [--variants default,two-pass-1.5] [--only SUBSTR] [--out F]

A screen: the package is unchanged, the variants are window_probe options (`--huber-px`, `--outlier-px`,
`--two-pass`, `--min-ncc`). `default` is the package's defaults: since session 27 with the tracker's feature
monitoring (session 26's sweep had none; `ncc-0` turns it off; since session 29 that monitoring is the misalignment
rule, `delta-*` other thresholds, and `ncc-*` the NCC floor in its place). Two probes at a time (2 cores).
"""
from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH))
from measure import results_header  # noqa: E402

TURNS = ("--N", "60", "--every", "6")
BIG = ("--W", "1242", "--H", "375")
REALISM = ("--movers", "3", "--noise", "2", "--exposure", "0.2")
STANDIN = ("--odometry-standin", "--start", "1.1", "--every", "5")
CASES: dict[str, tuple[str, ...]] = {
    **{f"turns640 s{s}": ("--seed", str(s), *TURNS) for s in (0, 1, 2, 11, 12, 13, 14, 15)},
    **{f"turns1242 s{s}": ("--seed", str(s), *TURNS, *BIG) for s in (21, 22, 23, 24)},
    **{f"standin s{s}": ("--seed", str(s), *STANDIN) for s in (31, 32, 33, 35, 36)},
    **{f"standin-realism s{s}": ("--seed", str(s), *STANDIN, *REALISM) for s in (34, 37)},
    **{f"corner-realism s{s}": ("--motion", "corner", "--N", "51", *BIG, *REALISM, "--seed", str(s), "--start", "0.9",
                                "--every", "5") for s in (5, 6, 7, 8, 9)},
    **{f"lens640 s{s}": ("--seed", str(s), "--N", "45", "--every", "6", "--lens=-0.28,0.07") for s in (0, 1)},
    **{f"start s3 {f}": ("--seed", "3", "--N", "48", "--every", "3", *BIG, "--start", f, "--dcx", dx, "--dcy", dy)
       for f, dx, dy in (("0.85", "20", "-10"), ("0.9", "-15", "8"), ("1.1", "12", "4"), ("1.2", "-20", "-5"))},
}
VARIANTS: dict[str, tuple[str, ...]] = {
    "default": (),
    "two-pass-1.5": ("--two-pass", "1.5"),
    "two-pass-2.5": ("--two-pass", "2.5"),
    "huber-0.5-outlier-1.5": ("--huber-px", "0.5", "--outlier-px", "1.5"),
    "outlier-1.5": ("--outlier-px", "1.5"),
    # the NCC floor alone (sessions 27-28's rule; ncc-0: no monitoring) and the misalignment rule's threshold
    **{f"ncc-{c}": ("--min-ncc", c, "--max-misalign", "0") for c in ("0", "0.9", "0.95", "0.97", "0.98")},
    **{f"delta-{c}": ("--max-misalign", c) for c in ("0.3", "0.5")},
}
LAST = re.compile(r"^kf (\d+) .*? fx ([+-][\d.]+)% cx ([+-][\d.]+) cy ([+-][\d.]+) sig ([\d.]+|inf)%")


def probe(args: tuple[str, ...]) -> dict:
    """window_probe.py with `args` -> its last round's fx error (%), cx and cy error (px), fx 1-sigma (%)."""
    out = subprocess.run([sys.executable, str(BENCH / "window_probe.py"), *args], cwd=BENCH, capture_output=True,
                         text=True, timeout=1200)
    rows = [m for m in map(LAST.match, out.stdout.splitlines()) if m]
    if not rows:
        return {"error": (out.stderr or out.stdout)[-300:]}
    m = rows[-1]
    return {"fx_pct": float(m[2]), "cx_px": float(m[3]), "cy_px": float(m[4]), "sigma_fx_pct": float(m[5]),
            "rounds": len(rows)}


def summary(rows: dict[str, dict]) -> dict:
    """Median / mean / worst |fx| over the cases, how many within 0.5 and 1 %, and the four starts' fx spread."""
    fx = [abs(r["fx_pct"]) for r in rows.values() if "fx_pct" in r]
    starts = [r["fx_pct"] for n, r in rows.items() if n.startswith("start ") and "fx_pct" in r]
    return {"cases": len(fx), "median_abs_fx_pct": round(statistics.median(fx), 3) if fx else None,
            "mean_abs_fx_pct": round(statistics.mean(fx), 3) if fx else None, "max_abs_fx_pct": max(fx, default=None),
            "within_0.5pct": sum(v <= 0.5 for v in fx), "within_1pct": sum(v <= 1.0 for v in fx),
            "start_fx_spread_pct": round(max(starts) - min(starts), 3) if len(starts) > 1 else None}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--only", default="", help="run only the cases whose name contains one of these (a,b,...)")
    ap.add_argument("--out", default=str(BENCH / "results" / "history" / "robust_sweep.json"))
    a = ap.parse_args()
    cases = {n: c for n, c in CASES.items() if any(o in n for o in a.only.split(","))}
    variants = a.variants.split(",")
    jobs = [(v, n) for v in variants for n in cases]
    with ThreadPoolExecutor(2) as pool:
        got = list(pool.map(lambda j: probe((*cases[j[1]], *VARIANTS[j[0]])), jobs))
    doc = {**results_header("bench/robust_sweep.py"), "cases": {n: " ".join(c) for n, c in cases.items()},
           "variants": {v: " ".join(VARIANTS[v]) for v in variants}, "results": {}}
    for (v, n), r in zip(jobs, got):
        doc["results"].setdefault(v, {})[n] = r
    doc["summary"] = {v: summary(doc["results"][v]) for v in variants}
    for v in variants:
        print(v, json.dumps(doc["summary"][v]))
        print("   ", " ".join(f"{n}:{r.get('fx_pct', 'ERR')}" for n, r in doc["results"][v].items()))
    Path(a.out).write_text(json.dumps(doc, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Template NCC against patch contrast under sensor noise, and static monitoring rules (a diagnostic).

The window tracker runs over one noisy synthetic sequence with its feature monitoring off (track_truth's
pipeline: rounds from the true K). Each refined observation gets its NCC with its birth template, its template's
grey-level std, and its error from the renderer's truth. Printed: by contrast quartile, the NCC of the accurate
observations (< 0.3 px) and the share of the tail (>= 1 px); by image side, what each floor leaves out; and, as a
static filter of the same observations, the tail left by fixed floors and by the `excess` rule of
bench/monitor_rules.py (dissimilarity above the track's first refinement's). bench/NOTES.md "Session 28".

    python bench/ncc_contrast.py --motion turns --seed 0 [--noise 2] [--exposure 0.2]
    python bench/ncc_contrast.py --odometry-standin --seed 33
"""
from __future__ import annotations

import argparse

import numpy as np

import track_truth as tt


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--motion", default="turns")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", type=float, default=2.0)
    ap.add_argument("--exposure", type=float, default=0.2)
    ap.add_argument("--odometry-standin", action="store_true", help="bench_odometry_turn's corner (1241x376)")
    a = ap.parse_args()
    from selfcal_ros.core.calib import tracks
    from selfcal_ros.data.synthetic import generate

    if a.odometry_standin:
        from bench_odometry_turn import K_ODOMETRY, SIZE

        seq = generate("corner", 51, a.seed, *SIZE, **K_ODOMETRY, noise=a.noise, exposure=a.exposure)
    else:
        seq = generate(a.motion, 60, a.seed, 1242, 375, noise=a.noise, exposure=a.exposure)
    ncc = tt.record_ncc()
    contrast: dict[int, float] = {}
    keep_templates = tracks.WindowTracker._keep_templates

    def recording(self, grey, ids, pts):
        keep_templates(self, grey, ids, pts)
        for t in ids.tolist():
            if t in self._template:
                contrast.setdefault(t, float(self._template[t].std()))

    tracks.WindowTracker._keep_templates = recording
    rows = tt.track_errors(seq, None, 0.0)
    e = np.linalg.norm(rows[:, 3:5] - rows[:, 5:7], axis=1)
    n = np.array([ncc.get((int(t), int(k)), np.nan) for t, k in rows[:, :2]])
    s = np.array([contrast.get(int(t), np.nan) for t in rows[:, 0]])
    m = np.isfinite(n) & np.isfinite(s)
    q = np.percentile(s[m], [0, 25, 50, 75, 100])
    print(f"{m.sum()} refined observations; template std quartiles {np.round(q, 1).tolist()}")
    for lo, hi in zip(q[:-1], q[1:]):
        b = m & (s >= lo) & (s <= hi)
        good, bad = b & (e < 0.3), b & (e >= 1)
        print(f"std {lo:5.1f}-{hi:5.1f}: n {b.sum():5d}, < 0.3 px median NCC {np.median(n[good]):.4f}, "
              f">= 1 px share {bad.mean() / b.mean():.3f} (median NCC {np.median(n[bad]) if bad.any() else np.nan:.4f}),"
              f" accurate ones below 0.98 {(n[good] < 0.98).mean():.3f}")
    x = rows[:, 5] - seq.K[0, 2]
    for side, sel in (("left", x < -200), ("middle", abs(x) <= 200), ("right", x > 200)):
        b = m & sel
        print(f"{side}: n {b.sum()}, below 0.98 {(n[b] < 0.98).mean():.3f}, below 0.95 {(n[b] < 0.95).mean():.3f}, "
              f">= 1 px {(e[b] >= 1).mean():.3f}")
    first: dict[int, float] = {}
    for t, k in sorted(ncc, key=lambda tk: tk[1]):
        first.setdefault(t, 1.0 - ncc[(t, k)])
    d, d0 = 1.0 - n, np.array([first.get(int(t), np.nan) for t in rows[:, 0]])
    ok = m & np.isfinite(d0)
    rules = {f"floor {f}": n >= f for f in (0.95, 0.97, 0.98)}
    rules.update({f"excess {t} & floor 0.9": (d - d0 <= t) & (n >= 0.9) for t in (0.005, 0.01, 0.02)})
    for name, keep in rules.items():
        k = ok & keep
        print(f"{name:24s} left out {1 - k.sum() / ok.sum():.3f}, >= 0.3 px {(e[k] >= 0.3).mean():.3f}, "
              f">= 1 px {(e[k] >= 1).mean():.3f}, accurate left out {(ok & ~keep & (e < 0.3)).sum() / (ok & (e < 0.3)).sum():.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

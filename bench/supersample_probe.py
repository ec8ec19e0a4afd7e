"""Does the 640x192 focal error come from the renderer's sampling? The same turns, point-sampled at 640x192 as
`selfcal synth` renders them, against rendered at 2x (1280x384) and area-averaged down to 640x192, the way a
sensor pixel integrates light over its area (a diagnostic).

Both bags share the seed's scene, trajectory and nominal error (15 %); the downsampled one's true K is the 2x K
halved with the pixel-centre shift ((c - 0.5) / 2). Replayed with launch_configs/synthetic.yaml and the learned
path off (it never changed a published K: bench/results/learned.json), so each pair costs ~1.5 min.

With --refine-lens: bench_distortion's refine case instead (the frames through plumb_bob k1 -0.28, k2 0.07, the
nominal's k1 30 % off, refine_distortion on, the principal point true).

    python bench/supersample_probe.py [--seeds 3 4 5 ...] [--factor 2] [--refine-lens] [--out F]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
from measure import write_results  # noqa: E402
from synthetic_replay import replay_synthetic  # noqa: E402

LENS_D = (-0.28, 0.07, 0.0, 0.0, 0.0)     # bench_distortion's D


def _lens():
    from selfcal_ros.core.cameras.distorted import LensDistortion

    return LensDistortion("plumb_bob", LENS_D)


def rendered(seed: int, factor: int, lens: bool):
    """Turns seed `seed` (60 frames) rendered at factor x 640x192 and area-averaged to 640x192 (factor 1: as
    rendered), with the 640 render's nominal error; `lens`: bench_distortion's refine case."""
    import cv2

    from selfcal_ros.data.synthetic import generate

    model = _lens() if lens else None
    # perturb_K's focal error is a ratio and its principal-point error a share of cx, cy: the factor x render's
    # nominal, scaled down like its K, is the 640 render's
    seq = generate("turns", 60, seed, 640 * factor, 192 * factor, nominal_error=0.0 if lens else 0.15,
                   **({"distortion": model} if lens else {}))
    if lens:     # bench_distortion: the focal 15 % long, the principal point true, k1 30 % off
        seq.K_nominal = seq.K @ np.diag([1.15, 1.15, 1.0])
        seq.distortion_nominal = model.with_radial(0.7 * LENS_D[0], LENS_D[1])
    if factor == 1:
        return seq
    seq.images = np.stack([cv2.resize(im, (640, 192), interpolation=cv2.INTER_AREA) for im in seq.images])
    seq.depth = np.stack([cv2.resize(z, (640, 192), interpolation=cv2.INTER_NEAREST) for z in seq.depth])
    seq.K, seq.K_nominal = _downscaled(seq.K, factor), _downscaled(seq.K_nominal, factor)
    return seq


def _downscaled(K: np.ndarray, factor: int) -> np.ndarray:
    """K (3, 3) of an image area-averaged by `factor`: focals / factor, and the principal point about the new pixel
    centres (each the mean of factor x factor old ones)."""
    out = K.copy()
    out[:2] /= factor
    out[:2, 2] = (K[:2, 2] - (factor - 1) / 2) / factor
    return out


def replay_error(seq, lens: bool) -> dict:
    r = replay_synthetic(seq, learn_online=False, refine_distortion=lens)
    e = r["error"]
    return {"fx_pct": round(e["fx_pct"], 3), "cx_px": round(e["cx_px"], 2),
            **({"k1_abs": round(e["k1_abs"], 4)} if "k1_abs" in e else {}),
            "accepted": sum(g["accepted"] for g in r["gate"])}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[3, 4, 5, 6, 7, 8, 9, 14, 15, 16, 17, 18, 19, 20])
    ap.add_argument("--factor", type=int, default=2)
    ap.add_argument("--refine-lens", action="store_true", help="bench_distortion's refine case (k1, k2 refined)")
    ap.add_argument("--out", default=None, help="results JSON (default: print only)")
    a = ap.parse_args()
    rows = []
    for s in a.seeds:
        point = replay_error(rendered(s, 1, a.refine_lens), a.refine_lens)
        area = replay_error(rendered(s, a.factor, a.refine_lens), a.refine_lens)
        rows.append({"seed": s, "point_sampled": point, "area_averaged": area})
        print(json.dumps(rows[-1]), flush=True)
    summary = {}
    for kind in ("point_sampled", "area_averaged"):
        fx = np.array([r[kind]["fx_pct"] for r in rows])
        summary[kind] = {"mean_fx_pct": float(fx.mean()), "sd_fx_pct": float(fx.std(ddof=1)) if len(fx) > 1 else 0.0,
                         "fx_within_0.5_pct": int((np.abs(fx) <= 0.5).sum()), "seeds": len(fx)}
    print(json.dumps(summary))
    if a.out:
        write_results(a.out, "bench/supersample_probe.py", factor=a.factor, refine_lens=a.refine_lens,
                      summary=summary, rows=rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

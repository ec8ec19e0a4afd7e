"""Does the 640x192 focal error come from the renderer's sampling? The same turns, point-sampled at 640x192 as
`selfcal synth` renders them, against rendered at 2x (1280x384) and area-averaged down to 640x192, the way a
sensor pixel integrates light over its area (a diagnostic).

Both bags share the seed's scene, trajectory and nominal error (15 %); the downsampled one's true K is the 2x K
halved with the pixel-centre shift ((c - 0.5) / 2). Replayed with launch_configs/synthetic.yaml and the learned
path off (it never changed a published K: bench/results/learned.json), so each pair costs ~1.5 min.

    python bench/supersample_probe.py [--seeds 3 4 5 ...] [--factor 2] [--out F]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
from measure import write_results  # noqa: E402


def supersampled(seed: int, factor: int):
    """Turns seed `seed` (60 frames) rendered at factor x 640x192 and area-averaged to 640x192, with the 640
    render's nominal error."""
    import cv2

    from selfcal_ros.data.synthetic import generate

    ref = generate("turns", 2, seed, 640, 192, nominal_error=0.15)
    seq = generate("turns", 60, seed, 640 * factor, 192 * factor, nominal_error=0.15)
    K = seq.K.copy()
    K[:2] /= factor
    K[:2, 2] = (seq.K[:2, 2] - (factor - 1) / 2) / factor      # pixel centres: the mean of factor x factor centres
    Kn = K.copy()
    Kn[0, 0] *= ref.K_nominal[0, 0] / ref.K[0, 0]
    Kn[1, 1] *= ref.K_nominal[1, 1] / ref.K[1, 1]
    Kn[:2, 2] += ref.K_nominal[:2, 2] - ref.K[:2, 2]
    seq.images = np.stack([cv2.resize(im, (640, 192), interpolation=cv2.INTER_AREA) for im in seq.images])
    seq.depth = np.stack([cv2.resize(d, (640, 192), interpolation=cv2.INTER_NEAREST) for d in seq.depth])
    seq.K, seq.K_nominal = K, Kn
    return seq


def replay_error(seq, bag: Path) -> dict:
    from selfcal_ros.data.synthetic import write_bag
    from selfcal_ros.params import load_params_yaml
    from selfcal_ros.replay import replay

    params = load_params_yaml(REPO / "launch_configs" / "synthetic.yaml")
    params.update(device="cpu", learn_online=False)
    r = replay(write_bag(seq, bag, overwrite=True), params)
    return {"fx_pct": round(r["error"]["fx_pct"], 3), "cx_px": round(r["error"]["cx_px"], 2),
            "accepted": sum(g["accepted"] for g in r["gate"])}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[3, 4, 5, 6, 7, 8, 9, 14, 15, 16, 17, 18, 19, 20])
    ap.add_argument("--factor", type=int, default=2)
    ap.add_argument("--out", default=None, help="results JSON (default: print only)")
    a = ap.parse_args()
    from selfcal_ros.data.synthetic import generate

    rows = []
    with tempfile.TemporaryDirectory() as td:
        for s in a.seeds:
            point = replay_error(generate("turns", 60, s, 640, 192, nominal_error=0.15), Path(td) / "point.mcap")
            area = replay_error(supersampled(s, a.factor), Path(td) / "area.mcap")
            rows.append({"seed": s, "point_sampled": point, "area_averaged": area})
            print(json.dumps(rows[-1]), flush=True)
    summary = {}
    for kind in ("point_sampled", "area_averaged"):
        fx = np.array([r[kind]["fx_pct"] for r in rows])
        summary[kind] = {"mean_fx_pct": float(fx.mean()), "sd_fx_pct": float(fx.std(ddof=1)) if len(fx) > 1 else 0.0,
                         "fx_within_0.5_pct": int((np.abs(fx) <= 0.5).sum()), "seeds": len(fx)}
    print(json.dumps(summary))
    if a.out:
        write_results(a.out, "bench/supersample_probe.py", factor=a.factor, summary=summary, rows=rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The window tracker's observations against the renderer's truth, by track age (a diagnostic, not a benchmark).

Every frame of one synthetic sequence goes through a WindowEstimator (rounds every 3 keyframes from the true K, so
that the tracker's epipolar and outlier rejections run as in a replay). At the end, each surviving track's birth
pixel is lifted with the rendered depth (only where the depth is smooth within 1 % around it) and projected into
every later keyframe with the true poses and K. Per age (keyframes since birth): the median |error|, the mean
error vector, and the least-squares scale of the error against the offset from the principal point (a scale-like
error there is what a focal length absorbs).

--aligned-mips renders with the texture's mip levels centred on each other (see `aligned_mips`): the
renderer's own sampling, not the tracker, then moves no texture between frames.

    python bench/track_truth.py [--motion turns] [--seed 21] [--W 1242] [--H 375] [--N 60] [--odometry-standin]
                                [--aligned-mips] [--affine-min-side S] [--ncc] [--out F]

--ncc runs the tracker without its feature monitoring and reports each refined observation's
correlation with its birth template against its error: by error band, and which floor would leave what out.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
from measure import results_header  # noqa: E402


def aligned_mips() -> None:
    """Patch the synthetic texture atlas so that level l samples at (u + 0.5) 2^-l - 0.5 (texel centres aligned
    across levels), for pinhole cameras too. The renderer samples pinhole scenes at u 2^-l, which places each
    level (2^l - 1) / 2 level-0 texels off the one below it: a surface whose level of detail changes between
    frames (it nears the camera) has its texture slide across it by up to half a pixel."""
    from selfcal_ros.data import texture

    sample = texture.TextureAtlas.sample
    texture.TextureAtlas.sample = (lambda self, tex, u, v, lod, centred=False:     # noqa: E731 (a patch)
                                   sample(self, tex, u, v, lod, True))


def pipeline_tracks(seq, every: int, affine_min_side: int | None = None, min_ncc: float | None = None):
    """The WindowEstimator's tracker after the whole sequence, with a round from the true K every `every`
    keyframes (so that its epipolar and outlier rejections run as in a replay)."""
    from selfcal_ros.core.calib.tracks import TrackerConfig, WindowTracker
    from selfcal_ros.core.calib.window_estimator import WindowEstimator
    from selfcal_ros.core.cameras.pinhole import PinholeCamera
    from selfcal_ros.core.keyframes import Keyframe

    K, W, H = seq.K, seq.width, seq.height
    truth = PinholeCamera(W, H, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    est = WindowEstimator()
    given = {k: v for k, v in (("affine_min_side", affine_min_side), ("min_template_ncc", min_ncc)) if v is not None}
    if min_ncc is not None:         # the NCC floor (0: no monitoring) in place of the misalignment rule
        given["max_misalignment_px"] = 0.0
    if given:
        est.tracker = WindowTracker(TrackerConfig(**given), est.window)

    def depth(x: torch.Tensor) -> torch.Tensor:
        return torch.full((len(x), 1, x.shape[2], x.shape[3]), 15.0)

    for i, im in enumerate(seq.images):
        net = torch.from_numpy(cv2.resize(im, (320, 96))).permute(2, 0, 1).float() / 255
        est.push(Keyframe(i, 0.1 * i, net, grey=cv2.cvtColor(im, cv2.COLOR_RGB2GRAY)))
        if (i >= 4 and i % every == every - 1) or i == len(seq.images) - 1:
            est.run_round(truth, depth)
    assert est.track_size[1] == W, "tracking at the image size (track_max_width)"
    return est.tracker


def birth_points(seq, tracker) -> dict[int, np.ndarray]:
    """track id -> (3,) world point of its first observation lifted with the rendered depth, for the tracks whose
    depth is smooth within 1 % around that pixel (elsewhere it sits on a depth edge and is not known)."""
    K, W, H = seq.K, seq.width, seq.height
    Ki, first, out = np.linalg.inv(K), {}, {}
    for f in tracker.frames:
        for tid, p in zip(f.ids.tolist(), f.pts):
            first.setdefault(tid, (f.kf, p.astype(np.float64)))
    for tid, (kf, (x, y)) in first.items():
        xi, yi = int(np.floor(x)), int(np.floor(y))
        if not (1 <= xi < W - 2 and 1 <= yi < H - 2):
            continue
        d = seq.depth[kf]
        patch = d[yi - 1:yi + 3, xi - 1:xi + 3]
        if patch.max() / patch.min() > 1.01:
            continue
        ax, ay = x - xi, y - yi
        z = (d[yi, xi] * (1 - ax) * (1 - ay) + d[yi, xi + 1] * ax * (1 - ay) + d[yi + 1, xi] * (1 - ax) * ay
             + d[yi + 1, xi + 1] * ax * ay)
        T = seq.poses[kf]
        out[tid] = T[:3, :3] @ (z * Ki @ np.array([x, y, 1.0])) + T[:3, 3]
    return out


def true_pixels(seq, kf: int, points: np.ndarray) -> np.ndarray:
    """(N, 3) world points -> (N, 2) their true pixels in keyframe kf (the sequence's pose and K)."""
    T = seq.poses[kf]
    q = (seq.K @ (T[:3, :3].T @ (points - T[:3, 3]).T)).T
    return q[:, :2] / q[:, 2:3]


def track_errors(seq, affine_min_side: int | None = None, min_ncc: float | None = None) -> np.ndarray:
    """(M, 7) rows (track id, keyframe, age, tracked x, y, true x, y) in image pixels, for every observation after
    its track's birth, of the tracks not rejected whose birth depth is known (birth_points)."""
    tracker = pipeline_tracks(seq, 3, affine_min_side, min_ncc)
    points = birth_points(seq, tracker)
    seen: dict[int, list[tuple[int, np.ndarray]]] = {}
    for f in tracker.frames:
        for tid, p in zip(f.ids.tolist(), f.pts):
            if tid not in tracker.rejected and tid in points:
                seen.setdefault(tid, []).append((f.kf, p.astype(np.float64)))
    rows = []
    for tid, obs in seen.items():
        born = obs[0][0]
        for kf, p in obs[1:]:
            q = true_pixels(seq, kf, points[tid][None])[0]
            rows.append((tid, kf, kf - born, p[0], p[1], q[0], q[1]))
    return np.array(rows)


def by_age(rows: np.ndarray, K: np.ndarray, max_age: int = 11) -> list[dict]:
    """Per age: n, median |error|, mean error (x, y), and the scale of the error against the offset from the
    principal point, in x and in y (LS fit e = s * offset; px per px)."""
    e = rows[:, 3:5] - rows[:, 5:7]
    age = rows[:, 2].astype(int)
    off = rows[:, 5:7] - K[:2, 2]
    ok = np.linalg.norm(e, axis=1) < 2.0    # the per-age statistics leave out mistracks (main counts the tail apart)
    out = []
    for a in range(1, max_age + 1):
        m = ok & (age == a)
        if m.sum() < 20:
            break
        s = (e[m] * off[m]).sum(0) / (off[m] ** 2).sum(0)
        med = float(np.median(np.linalg.norm(e[m], axis=1)))
        out.append({"age": a, "n": int(m.sum()), "median_abs_px": round(med, 3),
                    "mean_px": [round(float(v), 3) for v in e[m].mean(0)],
                    "scale_x_1e3": round(1e3 * float(s[0]), 3), "scale_y_1e3": round(1e3 * float(s[1]), 3)})
    return out


def refined_ncc(tracker, grey: np.ndarray, ids: np.ndarray, pts: np.ndarray
                ) -> tuple[list[int], list[int], np.ndarray]:
    """After WindowTracker._refine: the NCC of each refined track with its birth template at its refined point.
    ids (N,), pts (N, 2) refined -> (indices into ids that have a template, their track ids, (M,) NCC)."""
    from selfcal_ros.core.calib import tracks
    from selfcal_ros.core.calib.affine_klt import patch_offsets, template_ncc

    have = [i for i, t in enumerate(ids.tolist()) if t in tracker._template]
    sel = [int(ids[i]) for i in have]
    if not have:
        return have, sel, np.zeros(0, np.float32)
    side = tracks.lk_params(tracker.config, grey.shape[1])["winSize"][0]
    n = template_ncc(grey, np.stack([tracker._template[t] for t in sel]), patch_offsets(side), pts[have],
                     np.stack([tracker._warp[t] for t in sel]))
    return have, sel, n


def record_ncc() -> dict[tuple[int, int], float]:
    """Patch WindowTracker._refine to record each refined point's NCC with its birth template -> the record,
    (track id, keyframe serial) -> NCC (filled as the tracker runs; the serial is the keyframe here)."""
    from selfcal_ros.core.calib import tracks

    seen: dict[tuple[int, int], float] = {}
    refine = tracks.WindowTracker._refine

    def recording(self, grey, ids, pts):
        out, keep = refine(self, grey, ids, pts)
        _, sel, n = refined_ncc(self, grey, ids, out)
        seen.update({(t, self._serial): float(v) for t, v in zip(sel, n)})
        return out, keep

    tracks.WindowTracker._refine = recording
    return seen


def ncc_table(rows: np.ndarray, ncc: dict[tuple[int, int], float]) -> dict:
    """Observations' NCC by error band, and the tail left after leaving out those below each floor."""
    e = np.linalg.norm(rows[:, 3:5] - rows[:, 5:7], axis=1)
    n = np.array([ncc.get((int(t), int(k)), np.nan) for t, k in rows[:, :2]])
    m = np.isfinite(n)
    bands = {}
    for lo, hi in ((0, 0.3), (0.3, 1), (1, 4), (4, np.inf)):
        b = m & (e >= lo) & (e < hi)
        if b.any():
            bands[f"[{lo:g},{hi:g})px"] = {"n": int(b.sum()), "median": round(float(np.median(n[b])), 4),
                                           "p10": round(float(np.percentile(n[b], 10)), 4)}
    floors = {}
    for f in (0.9, 0.95, 0.97, 0.98):
        keep = m & (n >= f)
        floors[str(f)] = {"left_out": round(float(1 - keep.sum() / m.sum()), 3),
                          ">=0.3px": round(float((e[keep] >= 0.3).mean()), 3),
                          ">=1px": round(float((e[keep] >= 1).mean()), 3)}
    return {"observations": int(m.sum()), ">=0.3px": round(float((e[m] >= 0.3).mean()), 3),
            ">=1px": round(float((e[m] >= 1).mean()), 3), "bands": bands, "floors": floors}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--motion", default="turns")
    ap.add_argument("--seed", type=int, default=21)
    ap.add_argument("--W", type=int, default=1242)
    ap.add_argument("--H", type=int, default=375)
    ap.add_argument("--N", type=int, default=60)
    ap.add_argument("--odometry-standin", action="store_true",
                    help="bench_odometry_turn's stand-in instead (a corner, 51 frames, 1241x376, odometry K, clean)")
    ap.add_argument("--aligned-mips", action="store_true", help="render with the mip levels centred (aligned_mips)")
    ap.add_argument("--affine-min-side", type=int, default=None, help="TrackerConfig.affine_min_side")
    ap.add_argument("--ncc", action="store_true", help="NCC with the birth template against the error (see above)")
    ap.add_argument("--out", default=None, help="append the result as a JSON line to this file")
    a = ap.parse_args()
    if a.aligned_mips:
        aligned_mips()
    from selfcal_ros.data.synthetic import generate

    if a.odometry_standin:
        from bench_odometry_turn import K_ODOMETRY, SIZE

        seq = generate("corner", 51, a.seed, *SIZE, **K_ODOMETRY)
    else:
        seq = generate(a.motion, a.N, a.seed, a.W, a.H)
    ncc = record_ncc() if a.ncc else None
    rows = track_errors(seq, a.affine_min_side, 0.0 if a.ncc else None)
    if ncc is not None:
        print(json.dumps(ncc_table(rows, ncc)))
    table = by_age(rows, seq.K)
    e = np.linalg.norm(rows[:, 3:5] - rows[:, 5:7], axis=1)
    tail = {f">={t:g}px": round(float((e >= t).mean()), 4) for t in (0.3, 1.0, 4.0)}
    print(f"{len(rows)} observations, median |error| {np.median(e):.3f} px, shares {tail}")
    for r in table:
        print(json.dumps(r))
    if a.out:
        with open(a.out, "a") as f:
            f.write(json.dumps({**results_header("bench/track_truth.py"), "tail": tail, "by_age": table}) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Feature-monitoring rules for WindowTracker, patched on at run time for screens (the tracker's own is `delta`).

The tracker ends a refined track by `TrackerConfig.max_misalignment_px` (the `delta` rule below, adopted in session
29); before, when its patch's NCC with its birth template fell below a floor (`TrackerConfig.min_template_ncc`,
0.95). Under sensor noise that floor depends on the patch's contrast: a perfectly
tracked patch of grey-level std s correlates at about s^2 / (s^2 + noise^2), so a fixed floor ends accurate
low-contrast tracks first (bench/NOTES.md "Session 28"). The rules here:

- `floor:F`           the tracker's own rule at floor F (a check that the patch reproduces it);
- `excess:TAU:FLOOR`  a track ends when its dissimilarity (1 - NCC) exceeds the one at its first refinement by
                      more than TAU, or its NCC falls below FLOOR. The first refinement's dissimilarity holds the
                      noise of both frames and little deformation, so the excess is what the patch changed since.
- `delta:TAU`         a track ends when the misalignment its NCC drop amounts to exceeds TAU px (at 1242 px wide,
                      scaled to the tracking width): sqrt(2 (var_T (1 - NCC) - noise_var) / mean |grad T|^2),
                      with var_T and the gradient energy of its birth template, and noise_var the median
                      dissimilarity var_T (1 - NCC) of the tracks at their first refinement (this keyframe's, else
                      the last one). Contrast and texture scale drop out: the NCC drop is priced in pixels.
- `agedelta:TAU`      as `delta`, with the noise's share per track age: the median var_T (1 - NCC) of the refined
                      tracks of that age (pooled with older ones below 20), so an ordinary track's appearance
                      change at its age counts as noise (session 29: it thinned the real window more, not less).
- `both:F:TAU`        the tracker's own two rules together: the NCC floor F and the misalignment TAU.
- `weight:FLOOR:REF`  a track ends below FLOOR as the tracker's own rule, and no track ends for its NCC above it:
                      instead each refined observation's pixel sigma in the window's bundle grows by
                      sqrt((1 - NCC) / (1 - REF)) where NCC < REF (Huber threshold with it). Long tracks keep the
                      window's shape; the dubious observations weigh less.

Use: `install(rule)` in a process, or write a `selfcal` wrapper for the benches that start the CLI:

    python bench/monitor_rules.py --rule floor:0.98 --affine-min-side 11 --bin /tmp/mon   # then /tmp/mon/selfcal replay
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def install(rule: str, affine_min_side: int | None = None) -> None:
    """Patch WindowTracker._refine so that `rule` (see the module docstring) decides which refined tracks end;
    with `affine_min_side`, every tracker refines from that LK window up (11: at 640 px too)."""
    from selfcal_ros.core.calib import tracks
    from track_truth import refined_ncc

    if affine_min_side is not None:
        init = tracks.WindowTracker.__init__

        def sized(self, *a, **k) -> None:
            init(self, *a, **k)
            self.config.affine_min_side = affine_min_side

        tracks.WindowTracker.__init__ = sized

    kind, *args = rule.split(":")
    if kind not in ("floor", "excess", "weight", "delta", "agedelta", "both") or len(args) != (
            1 if kind in ("floor", "delta", "agedelta") else 2):
        raise SystemExit(f"unknown monitoring rule {rule!r}: floor:F, excess:TAU:FLOOR, delta:TAU, agedelta:TAU, "
                         "both:F:TAU or weight:FLOOR:REF")
    values = [float(v) for v in args]
    refine = tracks.WindowTracker._refine
    if kind == "weight":
        _weigh_observations(values[1])

    def ruled(self, grey: np.ndarray, ids: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if kind == "both":          # the tracker's own two rules at once: floor F and misalignment TAU
            self.config.min_template_ncc, self.config.max_misalignment_px = values
            return refine(self, grey, ids, pts)
        self.config.min_template_ncc = 0.0          # the tracker refines and keeps all; the rule below decides
        self.config.max_misalignment_px = 0.0
        out, keep = refine(self, grey, ids, pts)
        have, sel, n = refined_ncc(self, grey, ids, out)
        if not have:
            return out, keep
        if kind in ("floor", "weight"):
            keep[have] = n >= values[0]
            if kind == "weight":
                NCC.update({(t, self._kf_now): float(v) for t, v in zip(sel, n)})
            return out, keep
        if kind == "agedelta":
            scale = self.config.lk_reference_width / grey.shape[1]       # TAU is in px at the reference width
            keep[have] = _age_delta(self, sel, n.astype(np.float64)) * scale <= values[0]
            return out, keep
        if kind == "delta":
            scale = self.config.lk_reference_width / grey.shape[1]
            keep[have] = self._misalignment(sel, n.astype(np.float64)) * scale <= values[0]
            return out, keep
        first = self.__dict__.setdefault("_first_dissimilarity", {})
        for t in [t for t in first if t not in self._template]:      # ended tracks' baselines go with them
            del first[t]
        d0 = np.array([first.setdefault(t, 1.0 - float(v)) for t, v in zip(sel, n)])
        keep[have] = ((1.0 - n) <= d0 + values[0]) & (n >= values[1])
        return out, keep

    tracks.WindowTracker._refine = ruled


def _age_delta(tracker, sel: list[int], n: np.ndarray) -> np.ndarray:
    """The `agedelta` rule's misalignment (tracking px): as `delta`, with the noise's share taken per track age, the
    median var_T (1 - NCC) of the refined tracks of that age (pooled with older ones below 20 tracks): the
    dissimilarity an ordinary track has at that age, sensor noise and appearance change together."""
    var = np.array([tracker._tstats[t][0] for t in sel])
    g2 = np.array([tracker._tstats[t][1] for t in sel])
    D = var * (1.0 - n)
    age = np.array([tracker._serial - tracker._born.get(t, tracker._serial) for t in sel])
    noise = np.full(len(sel), float(np.median(D)))
    for a in np.unique(age):
        pool = age == a if (age == a).sum() >= 20 else age >= a
        if pool.sum() >= 20:
            noise[age == a] = float(np.median(D[pool]))
    tracker._unrefined.difference_update(sel)
    return np.sqrt(2.0 * np.maximum(0.0, D - noise) / np.maximum(g2, 1e-9))


NCC: dict[tuple[int, int], float] = {}     # (track id, keyframe) -> its refined NCC, for the `weight` rule


def _weigh_observations(ref: float) -> None:
    """Record the keyframe each tracker step is for, and give each bundle observation the pixel sigma its NCC
    sets (the `weight` rule): GeneralSFMFactor2 gets a Huber noise model of its own per observation."""
    import gtsam
    from selfcal_ros.core.calib import tracks, window_ba

    add = tracks.WindowTracker.add

    def add_at(self, kf, *a, **k):
        self._kf_now = kf
        return add(self, kf, *a, **k)

    tracks.WindowTracker.add = add_at
    sfm = window_ba.CalKind.sfm_factor
    base = window_ba.WindowConfig.huber_px / 1.345

    def weighed(self, measured, noise, x, lm, k):
        ncc = NCC.get((gtsam.Symbol(lm).index(), gtsam.Symbol(x).index()))
        if ncc is not None and ncc < ref:
            scale = float(np.sqrt((1.0 - ncc) / (1.0 - ref)))
            noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345),
                                                   gtsam.noiseModel.Isotropic.Sigma(2, base * scale))
        return sfm(self, measured, noise, x, lm, k)

    window_ba.CalKind.sfm_factor = weighed


def write_wrapper(rule: str, bin_dir: Path, affine_min_side: int | None = None) -> Path:
    """A `selfcal` executable in bin_dir that installs `rule` (and `affine_min_side`) and runs the CLI -> its
    path."""
    bin_dir.mkdir(parents=True, exist_ok=True)
    exe = bin_dir / "selfcal"
    exe.write_text(f"#!{sys.executable}\nimport sys\nsys.path.insert(0, {str(REPO / 'bench')!r})\n"
                   f"import monitor_rules\nmonitor_rules.install({rule!r}, {affine_min_side!r})\n"
                   "from selfcal_ros.cli import main\nsys.exit(main())\n")
    exe.chmod(0o755)
    return exe


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rule", required=True, help="floor:F or excess:TAU:FLOOR")
    ap.add_argument("--bin", required=True, help="folder for the selfcal wrapper")
    ap.add_argument("--affine-min-side", type=int, default=None, help="TrackerConfig.affine_min_side (11: 640 px)")
    a = ap.parse_args()
    install(a.rule, a.affine_min_side)               # fails here, not in every replay, on a bad rule
    print(write_wrapper(a.rule, Path(a.bin), a.affine_min_side))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Why one method is behind the other, measured (called by bench/compare.py after the main table).

1. COLMAP observability: map the same features again with K held at the truth and compare that reprojection
   error with the one COLMAP reached at its own K. A tiny difference means the data cannot tell the two apart
   (an observability limit, not a solver bug); the per-frame yaw / pitch from COLMAP's poses says which motion
   was missing.
2. selfcal ablation: the same OnlineCalibrator `selfcal replay` runs, driven in-process on the same synthetic
   frames, with (a) its own depth and pose nets, (b) ground-truth depth, (c) ground-truth depth and pose,
   (d) as (c) with fy free of the aspect tie; the estimate after half and all rounds says whether more steps
   would help. Which switch closes the gap says whether depth, pose, the tie or steps limit it.
3. Where the time goes: COLMAP's extract / match / map split, selfcal's steps and seconds per step.
"""
from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from colmap import k_error, run_colmap

REPO = Path(__file__).resolve().parents[1]


def run_all(rows: list[dict[str, Any]], work: Path, quick: bool = False, budget_s: float = 0.0,
            replay_args: list[str] | None = None) -> dict[str, Any]:
    """All diagnoses within `budget_s` seconds (0 = unbounded); each one that cannot run says why."""
    deadline = time.monotonic() + budget_s if budget_s > 0 else math.inf
    items = []
    steps = (("COLMAP observability", lambda: colmap_observability(rows, work, deadline)),
             ("selfcal ablation", lambda: selfcal_ablation(rows, work, quick, deadline, replay_args or [])),
             ("time split", lambda: time_split(rows, work)))
    steps = steps[:1] + (("COLMAP one focal", lambda: colmap_one_focal(rows, work, deadline)),) + steps[1:]
    for title, fn in steps:
        try:
            item = fn()
        except Exception as e:  # noqa: BLE001 - a diagnosis that breaks is reported; the benchmark still stands
            item = {"title": title, "text": f"(could not run: {type(e).__name__}: {e})"}
        if item:
            items.append(item)
    return {"items": items}


def _ran(row: dict[str, Any], method: str) -> dict[str, Any] | None:
    m = row.get("methods", {}).get(method)
    return m if m and m.get("ran") else None


def _pick(rows: list[dict[str, Any]], quick: bool = False) -> list[dict[str, Any]]:
    """One row per kind of data (turns, straight, KITTI) at its first resolution: the diagnosis is about the data."""
    seen, out = set(), []
    for r in rows:
        key = (r["kind"], r["motion"])
        if r.get("skipped") or key in seen or not _ran(r, "colmap"):
            continue
        if r["motion"] == "turns" and r["seed"] != 0:
            continue
        seen.add(key)
        out.append(r)
    return out


# ---------------------------------------------------------------------------------------------- 1


def colmap_observability(rows: list[dict[str, Any]], work: Path, deadline: float = math.inf) -> dict[str, Any]:
    table_rows = []
    for r in _pick(rows):
        if deadline - time.monotonic() < 30:
            table_rows.append([r["name"], "not run: time budget spent", "", "", "", "", "", "", ""])
            continue
        cm = r["methods"]["colmap"]
        cwork = work / r["name"] / "colmap"
        db = cwork / "database.db"
        if not db.is_file() or not r.get("truth"):
            continue
        at_truth = run_colmap(cwork / "images", r["truth"], r["truth"], work / r["name"] / "colmap_at_truth",
                              refine="none", database=db, timeout_s=min(600.0, max(10.0, deadline - time.monotonic())),
                              map_timeout_s=120)
        mo = cm.get("motion") or at_truth.get("motion") or {}
        e = cm.get("error")
        e_txt = _fmt_err(e) if e else (f"({_fmt_err(cm['error_unusable'])}: fragment)"
                                        if cm.get("error_unusable") else "—")
        d_reproj = (cm["reproj_px"] - at_truth["reproj_px"]
                    if cm.get("reproj_px") is not None and at_truth.get("reproj_px") is not None else None)
        table_rows.append([r["name"], mo.get("yaw_deg"), mo.get("pitch_deg"),
                           f"{cm.get('registered')}/{cm.get('images')}", f"{at_truth.get('registered')}/"
                           f"{at_truth.get('images')}", cm.get("reproj_px"), at_truth.get("reproj_px"), d_reproj,
                           e_txt])
    return {"title": "COLMAP: can the reprojection error tell its K from the truth?",
            "text": "Same features and matches, mapped again with K held at the truth (no refinement). 'yaw', "
                    "'pitch' = median rotation between consecutive frames from COLMAP's own poses (deg/frame). "
                    "When 'Δ reproj' (COLMAP's K minus the truth's) is ~0 or negative while the K error is large, "
                    "bundle adjustment is minimising a flat valley: the motion does not observe K, and more "
                    "iterations or a better solver cannot help. Forward motion observes neither focal length "
                    "(DESIGN.md §1); yaw observes fx, pitch fy.",
            "table": {"header": ["dataset", "yaw °/frame", "pitch °/frame", "registered (free K)",
                                 "registered (K = truth)", "reproj free px", "reproj at truth px",
                                 "Δ reproj px", "COLMAP K error"], "rows": table_rows}}


def colmap_one_focal(rows: list[dict[str, Any]], work: Path, deadline: float = math.inf) -> dict[str, Any]:
    """COLMAP again (same matches) with SIMPLE_PINHOLE: one focal length, i.e. COLMAP's own aspect tie."""
    table_rows = []
    for r in _pick(rows):
        cm = r["methods"]["colmap"]
        cwork = work / r["name"] / "colmap"
        if not (cwork / "database.db").is_file():
            continue
        if deadline - time.monotonic() < 30:
            table_rows.append([r["name"], "not run: time budget spent", "", "", ""])
            continue
        one = run_colmap(cwork / "images", r["nominal"], r["truth"], work / r["name"] / "colmap_one_focal",
                         database=cwork / "database.db", camera_model="SIMPLE_PINHOLE",
                         timeout_s=min(600.0, max(10.0, deadline - time.monotonic())), map_timeout_s=120)
        table_rows.append([r["name"], f"{cm.get('registered')}/{cm.get('images')}",
                           _fmt_err(cm.get("error") or cm.get("error_unusable")),
                           f"{one.get('registered')}/{one.get('images')}",
                           _fmt_err(one.get("error") or one.get("error_unusable")) +
                           ("" if one.get("produced_calibration") else f" ({one.get('reason')})")])
    return {"title": "COLMAP with one focal length (SIMPLE_PINHOLE: fx = fy)",
            "text": "The same matches mapped again with a single shared focal length started at sqrt(fx·fy) of the "
                    "nominal, cx and cy still refined: COLMAP's equivalent of selfcal's aspect tie (here with the "
                    "true aspect of 1, which the synthetic and KITTI cameras have). If this calibrates where "
                    "free fx, fy fragment the map, the missing pitch (fy unobservable) is what breaks PINHOLE.",
            "table": {"header": ["dataset", "PINHOLE registered", "PINHOLE K error", "SIMPLE_PINHOLE registered",
                                 "SIMPLE_PINHOLE K error"], "rows": table_rows}}


def _fmt_err(e: dict[str, float] | None) -> str:
    if not e:
        return "—"
    return f"fx {e['fx_pct']:+.2f} %, fy {e['fy_pct']:+.2f} %, cx {e['cx_px']:+.1f}, cy {e['cy_px']:+.1f} px"


# ---------------------------------------------------------------------------------------------- 2


def selfcal_ablation(rows: list[dict[str, Any]], work: Path, quick: bool = False, deadline: float = math.inf,
                     replay_args: list[str] | tuple = ()) -> dict[str, Any] | None:
    """In-process OnlineCalibrator on synthetic turns (seed 0, first resolution) with GT depth / pose switches."""
    row = next((r for r in rows if r["kind"] == "synth" and r["motion"] == "turns" and not r.get("skipped")), None)
    if row is None or quick:  # --quick: a CPU round costs seconds; the ablation is for the full run
        return None
    import torch

    from selfcal_ros.core.cameras.pinhole import PinholeCamera
    from selfcal_ros.data.synthetic import generate

    torch.set_num_threads(2)
    seq = generate(row["motion"], frames=row["frames"], seed=row["seed"], width=row["width"], height=row["height"],
                   nominal_error=0.1)
    truth = {"fx": seq.K[0, 0], "fy": seq.K[1, 1], "cx": seq.K[0, 2], "cy": seq.K[1, 2]}
    nominal = PinholeCamera.from_K(seq.K_nominal, row["width"], row["height"])
    params = _replay_params(list(replay_args))
    variants = [("GT depth (scaled to the net's depth)", True, False, {}), ("GT depth + GT pose", True, True, {}),
                ("GT depth + GT pose, fy free (no aspect tie)", True, True, {"aspect_tie": False})]
    table_rows, note = [], ""
    # The nets' own result is the benchmark row's replay (same frames, parameters, model and schedule).
    rep = _ran(row, "selfcal")
    if rep and rep.get("candidates"):
        errs = [k_error(c, truth) for c in rep["candidates"]]
        half = len(errs) // 2
        table_rows.append(["nets (= the replay row)", _fmt_err(errs[half - 1] if half >= 1 else None),
                           _fmt_err(errs[-1]), _fmt_err(rep.get("error")),
                           f"{rep.get('accepted')}/{rep.get('rounds')}", rep.get("steps"),
                           rep.get("yaw_median_deg"), rep.get("pitch_median_deg"), rep.get("wall_s")])
    else:
        table_rows.append(["nets (= the replay row)", "no replay result: " + ((rep or {}).get("reason") or
                                                                          "replay did not run"),
                           "", "", "", "", "", "", ""])
    for label, gt_depth, gt_pose, change in variants:
        if deadline - time.monotonic() < 30:
            table_rows.append([label, "not run: time budget spent", "", "", "", "", "", "", ""])
            continue
        try:
            res = drive({**params, **change}, nominal, seq, gt_depth, gt_pose)
        except Exception as e:  # noqa: BLE001 - e.g. no bundled model yet: say so in the row
            table_rows.append([label, f"not run: {e}", "", "", "", "", "", "", ""])
            continue
        errs = [k_error(c, truth) for c in res["candidates"]]
        half = len(errs) // 2
        table_rows.append([label, _fmt_err(errs[half - 1] if half >= 1 else None),
                           _fmt_err(errs[-1] if errs else None), _fmt_err(k_error(res["published"], truth)),
                           f"{res['accepted']}/{res['rounds']}", res["steps"], res["yaw_deg"], res["pitch_deg"],
                           res["wall_s"]])
        note = note if note and "untrained" not in note else res["model"]
    nominal_aspect = seq.K_nominal[0, 0] / seq.K_nominal[1, 1]
    true_aspect = seq.K[0, 0] / seq.K[1, 1]
    return {"title": "selfcal: which input limits the accuracy (depth, pose, aspect tie, steps)?",
            "text": f"`{row['name']}` frames through the OnlineCalibrator `selfcal replay` builds (same parameters, "
                    "same model, same schedule: a round every `keyframes_per_round` keyframes, then "
                    "`idle_rounds`), in-process so ground truth can replace the nets. 'candidate' = the "
                    "aggregated estimate before the gate after half and after all rounds (does more training "
                    "still help?), 'published' = what the gate let through. If ground-truth depth closes most of "
                    "the gap, depth quality limits selfcal; if ground-truth pose does, pose. The aspect tie "
                    "(fy = fx × nominal fx/fy, on by default) makes fy inherit the nominal's aspect error: here "
                    f"nominal fx/fy = {nominal_aspect:.4f} vs true {true_aspect:.4f}, i.e. "
                    f"{100 * (nominal_aspect / true_aspect - 1):+.1f} % on fy even with a perfect fx, unless fy "
                    f"is learned on its own. Model: {note or 'see rows'}.",
            "table": {"header": ["variant", "candidate, half the rounds", "candidate, all rounds", "published",
                                 "accepted / rounds", "steps", "yaw °/kf", "pitch °/kf", "wall s"],
                      "rows": table_rows}}


def _replay_params(replay_args: list[str]) -> dict[str, Any]:
    """The parameters `selfcal replay` would use with these extra arguments (--params FILE, --model CKPT)."""
    from selfcal_ros.params import check_value, defaults, load_params_yaml

    params = defaults()
    if "--params" in replay_args:
        path = Path(replay_args[replay_args.index("--params") + 1])
        params = load_params_yaml(str(path if path.is_absolute() else REPO / path))
    if "--model" in replay_args:
        params["model_path"] = check_value("model_path", replay_args[replay_args.index("--model") + 1])
    params["device"] = "cpu"
    return params


def drive(params: dict[str, Any], nominal: Any, seq: Any, gt_depth: bool, gt_pose: bool) -> dict[str, Any]:
    """Replay's schedule over `seq`, with ground-truth depth and/or pose handed to the calibrator when asked."""
    import torch

    from selfcal_ros.errors import UserError
    from selfcal_ros.loading import calibrator_from_params

    torch.manual_seed(int(params.get("seed", 0)))
    model_note = Path(params.get("model_path") or "bundled default model").name
    try:
        cal = calibrator_from_params(params, nominal)
    except UserError:
        if not (gt_depth and gt_pose):
            raise
        # Depth and pose both given: the nets' outputs are replaced, so untrained nets measure the same thing.
        from selfcal_ros.core.calibrator import CalibratorConfig, OnlineCalibrator
        from selfcal_ros.core.model import ModelConfig, SelfCalModel

        config = CalibratorConfig.from_params(params)
        # net size 0 = "the checkpoint's": without one, the calibrator's own default size
        model = SelfCalModel(ModelConfig(width=config.net_width or CalibratorConfig.net_width,
                                         height=config.net_height or CalibratorConfig.net_height))
        cal = OnlineCalibrator(model, nominal, config)
        model_note = "untrained nets (no bundled model; their outputs are replaced by the ground truth)"
    t0 = time.perf_counter()
    candidates, yaw, pitch, accepted = [], [], [], 0

    def one_round() -> None:
        nonlocal accepted
        est = cal.run_round()
        candidates.append(est.camera.as_dict())
        accepted += int(est.accepted)
        yaw.append(est.excitation.get("yaw", math.nan))
        pitch.append(est.excitation.get("pitch", math.nan))

    per_round, idle = int(params.get("keyframes_per_round", 2)), int(params.get("idle_rounds", 5))
    for i, stamp in enumerate(seq.stamps):
        depth = seq.depth[i] if gt_depth else None
        if gt_depth and not gt_pose:
            # With the pose net's translation, metric depth would disagree with its (monocular, arbitrary) scale;
            # scaling the true depth to the net's median tests depth *shape*, the part the pose cannot absorb.
            depth = depth * _net_depth_median(cal, seq.images[i]) / float(np.median(depth))
        kept = cal.add_frame(float(stamp), seq.images[i], depth, seq.poses[i] if gt_pose else None)
        if kept and cal.ready() and cal.keyframes_since_round >= per_round:
            one_round()
    for _ in range(idle):
        if not cal.ready():
            break
        one_round()
    return {"candidates": candidates, "published": cal.published.as_dict(), "rounds": cal.rounds,
            "steps": cal.steps, "accepted": accepted, "model": model_note,
            "yaw_deg": float(np.nanmedian(yaw)) if yaw else None,
            "pitch_deg": float(np.nanmedian(pitch)) if pitch else None, "wall_s": time.perf_counter() - t0}


def _net_depth_median(cal: Any, image: np.ndarray) -> float:
    """Median of the calibrator's own depth prediction for `image` (H, W, 3) uint8, at the net size."""
    import torch

    from selfcal_ros.core.calibrator import to_net_tensor

    tensor, _ = to_net_tensor(image, cal.config.net_width, cal.config.net_height)
    with torch.no_grad():
        depth = cal.model.predict_depth(tensor[None].to(cal.device))
    return float(depth.median())


# ---------------------------------------------------------------------------------------------- 3


def time_split(rows: list[dict[str, Any]], work: Path) -> dict[str, Any]:
    table_rows = []
    for r in rows:
        if r.get("skipped"):
            continue
        c, s = _ran(r, "colmap"), _ran(r, "selfcal")
        t = (c or {}).get("timing", {})
        steps = (s or {}).get("steps")
        s_wall = (s or {}).get("wall_s")
        table_rows.append([r["name"], f"{r['width']}x{r['height']}", r["frames"], t.get("extract_s"),
                           t.get("match_s"), t.get("map_s"), (c or {}).get("wall_s"), steps, s_wall,
                           (s_wall / steps) if s_wall and steps else None])
    return {"title": "Where the time goes",
            "text": "COLMAP's phases from inside its child (SIFT extraction, matching + geometric verification, "
                    "incremental mapping with BA); selfcal's wall time includes start-up (imports, model load) "
                    "and decoding, so 's/step' is an upper bound on the cost of one fine-tuning step.",
            "table": {"header": ["dataset", "size", "frames", "COLMAP extract s", "match s", "map s",
                                 "COLMAP total s", "selfcal steps", "selfcal total s", "s/step"],
                      "rows": table_rows}}


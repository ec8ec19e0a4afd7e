"""Replay a bag through the OnlineCalibrator offline (deterministic) -> the DESIGN.md §3 report, and its plot.

Schedule: `session.RoundSchedule`, not live: a round after every `keyframes_per_round` new keyframes, then
`idle_rounds` rounds on the final buffer, as the node does when the stream stops.

Fisheye (params camera_model ucm | eucm | ds): the bag's `equidistant` camera_info (nominal and truth) is converted
to the model (a least-squares fit over the valid field of view); initial / final / truth then carry the native
parameters, `error` adds each shape parameter's absolute error, and `equidistant` holds the K, D that the node
would publish for the final camera with the RMS residual (px) of that fit.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any, Callable

from selfcal_ros.core.cameras.models import PARAM_NAMES
from selfcal_ros.core.cameras.base import Camera
from selfcal_ros.core.cameras.registry import camera_from_info
from selfcal_ros.core.cameras.distorted import NO_LENS, DistortedPinhole, LensDistortion
from selfcal_ros.core.cameras.fisheye import EQUIDISTANT
from selfcal_ros.errors import UserError



def _error(cam: Camera, truth: Camera) -> dict[str, float]:
    err = {"fx_pct": 100.0 * (cam.fx - truth.fx) / truth.fx, "fy_pct": 100.0 * (cam.fy - truth.fy) / truth.fy,
           "cx_px": cam.cx - truth.cx, "cy_px": cam.cy - truth.cy}
    c, t = cam.as_dict(), truth.as_dict()
    err.update({f"{n}_abs": c[n] - t[n] for n in list(t)[4:]})    # a fisheye's shape parameters
    return err


def _camera(info: dict, camera_model: str, bag: str | Path) -> Camera:
    """The bag's CameraInfo as a camera of `camera_model` (UserError when they do not fit together)."""
    try:
        return camera_from_info(info, camera_model)
    except UserError as e:
        raise UserError(f"{bag}: {e} (--camera-model)") from None


def _equidistant(cam: Camera | None) -> dict[str, Any] | None:
    """K, D and the RMS fit residual (px) of the equidistant CameraInfo the node publishes for a fisheye camera."""
    info, rms = cam.camera_info_and_residual() if cam is not None else (None, None)
    if rms is None:                                     # a pinhole: its CameraInfo is exact, no fit
        return None
    return {"distortion_model": EQUIDISTANT, "k": info["k"], "d": info["d"], "fit_rms_px": rms}


def _round_entry(est, t: float, wall_s: float) -> dict[str, Any]:
    d = est.decision
    return {"t": t, "wall_s": wall_s, "accepted": bool(d.accepted), "reason": d.reason, "code": d.code.value,
            "round": est.round,
            "confidence": d.confidence, "candidate": est.camera.as_dict(), "loss": est.loss,
            "loss_published": est.loss_published, "loss_candidate": est.loss_candidate,
            "excitation": est.excitation, "observable": est.observable,
            "learned": None if est.learned is None else {**est.learned.camera.pinhole.as_dict(),
                                                         "sigma_rel": est.learned.sigma_rel,
                                                         "settled": est.learned.settled,
                                                         "loss_first": est.learned.loss_first,
                                                         "loss_last": est.learned.loss_last}}


def replay(bag: str | Path, params: dict[str, Any], log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the calibrator over `bag` with node parameters `params` -> report dict (DESIGN.md §3 schema)."""
    import torch

    from selfcal_ros.data.bags import INFO_TOPIC, TRUTH_TOPIC, bag_damage, read_camera_info, read_frames
    from selfcal_ros.loading import calibrator_from_params
    from selfcal_ros.session.schedule import RoundSchedule

    t_start = time.perf_counter()
    torch.manual_seed(int(params.get("seed", 0)))
    damage = bag_damage(bag)        # a bag cut mid-file: replayed as far as it is readable, said once
    info = read_camera_info(bag, INFO_TOPIC)
    if info is None:
        raise UserError(f"{bag} has no {INFO_TOPIC}: a replay needs the nominal calibration to start from")
    camera_model = params.get("camera_model", "pinhole")
    nominal = _camera(info, camera_model, bag)
    truth_info = read_camera_info(bag, TRUTH_TOPIC)
    truth = _camera(truth_info, camera_model, bag) if truth_info else None
    if log and nominal.fit_rms_px is not None:
        log(f"nominal {EQUIDISTANT} camera_info converted to {camera_model}: "
            + " ".join(f"{k} {v:.4f}" for k, v in nominal.as_dict().items()) + f" (fit RMS {nominal.fit_rms_px:.3f} px)")
    lens = LensDistortion.from_camera_info(info) if camera_model == "pinhole" else None
    cal = calibrator_from_params(params, nominal, distortion=lens)
    if truth is not None and cal.nominal.lens is not None:   # refine_distortion: k1, k2 are judged too
        truth = DistortedPinhole.of(truth, LensDistortion.from_camera_info(truth_info) or NO_LENS)
    schedule = RoundSchedule.from_params(params, live=False)
    published: list[dict[str, Any]] = []
    gate: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []
    t0 = None
    frames = 0

    def run(t: float) -> None:
        est = cal.run_round()
        gate.append(_round_entry(est, t, time.perf_counter() - t_start))
        if est.accepted:
            published.append({"t": t, **est.published.as_dict(), "confidence": est.confidence})
        if log:
            shape = "".join(f" {k} {v:.4f}" for k, v in list(est.camera.as_dict().items())[4:])
            log(f"round {est.round:3d} t {t:6.2f} s  fx {est.camera.fx:8.2f} fy {est.camera.fy:8.2f} "
                f"cx {est.camera.cx:7.2f} cy {est.camera.cy:7.2f}{shape}  {est.reason}")

    for frame in read_frames(bag):
        if t0 is None:
            t0 = frame.stamp
        frames += 1
        t = frame.stamp - t0
        kept = cal.add_frame(frame.stamp, frame.image)
        for note in cal.pop_events():
            events.append({"t": t, "message": note})
            if log:
                log(note)
        if not published:  # what the node publishes at start-up: the nominal, at the image size
            published.append({"t": t, **cal.published.as_dict(), "confidence": 0.0})
        if kept and schedule.due(cal):
            run(t)
    t_end = 0.0 if t0 is None else frame.stamp - t0
    for _ in range(schedule.idle_rounds):
        if not cal.ready():
            break
        run(t_end)
    size = cal.image_size
    nominal = cal.nominal
    initial = nominal.scaled(*size) if size else nominal
    final = cal.published if size else None
    truth_img = truth.scaled(*size) if (truth and size) else truth
    if gate:
        reason = gate[-1]["reason"]
    else:  # no round ran, so no gate decision: say why
        reason = (f"no round ran: {cal.keyframes} keyframes of {frames} frames (image motion below "
                  f"{params['min_keyframe_motion_px']} px, or time gaps > {params['max_time_gap_s']} s), "
                  f"{len(cal.buffer)} triplets; the nominal K stays published")
    return {"reason": reason, "frames": frames, "steps": cal.steps, "net_steps": cal.net_steps, "rounds": cal.rounds, "keyframes": cal.keyframes,
            "wall_s": time.perf_counter() - t_start,
            "image_size": list(size) if size else None,
            "initial": initial.as_dict(), "truth": truth_img.as_dict() if truth_img else None,
            "final": final.as_dict() if final else None,
            "error": _error(final, truth_img) if (final and truth_img) else None,
            "initial_error": _error(initial, truth_img) if truth_img else None,
            "published": published, "gate": gate, "events": events, "damage": damage,
            "camera_model": camera_model,
            "nominal_fit_rms_px": nominal.fit_rms_px,   # equidistant -> model conversion
            "equidistant": _equidistant(final),
            # what the node publishes with the K: the nominal's D, held, or the refined one (pinhole)
            "distortion": _distortion(final or cal.published, lens)}


def _distortion(cam: Camera, held) -> dict[str, Any] | None:
    lens = cam.lens or held
    return {"model": lens.model, "d": list(lens.coeffs)} if lens else None


def write_report(report: dict[str, Any], path: str | Path) -> None:
    from selfcal_ros.core.files import atomic_write_text

    def clean(v: Any) -> Any:  # JSON has no NaN
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list):
            return [clean(x) for x in v]
        return v

    atomic_write_text(path, json.dumps(clean(report), indent=1))


def plot_report(report: dict[str, Any], path: str | Path) -> None:
    """fx, fy, cx, cy against stream time: per-round candidates, published K (steps), truth, nominal, and
    accept (green triangle) / hold (grey x) decisions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    gate, pub = report["gate"], report["published"]
    t_end = max([g["t"] for g in gate] + [p["t"] for p in pub] + [1.0])
    for ax, name in zip(axes, PARAM_NAMES):
        if gate:
            ax.plot([g["t"] for g in gate], [g["candidate"][name] for g in gate], ".-", color="tab:blue",
                    lw=0.8, ms=3, label="candidate")
            acc = [g for g in gate if g["accepted"]]
            hold = [g for g in gate if not g["accepted"]]
            ax.plot([g["t"] for g in hold], [g["candidate"][name] for g in hold], "x", color="0.6", ms=4, label="hold")
            ax.plot([g["t"] for g in acc], [g["candidate"][name] for g in acc], "^", color="tab:green", ms=6,
                    label="accept")
        if pub:
            ax.step([p["t"] for p in pub] + [t_end], [p[name] for p in pub] + [pub[-1][name]], where="post",
                    color="tab:orange", lw=1.5, label="published")
        ax.axhline(report["initial"][name], color="tab:red", ls=":", label="nominal")
        if report.get("truth"):
            ax.axhline(report["truth"][name], color="k", ls="--", label="truth")
        ax.set_ylabel(f"{name} [px]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=7, ncol=6)
    axes[-1].set_xlabel("stream time [s]")
    err = report.get("error")
    title = f"replay: {report['frames']} frames, {len(gate)} rounds"
    if err:
        title += f"; final error fx {err['fx_pct']:+.2f} %, fy {err['fy_pct']:+.2f} %, cx {err['cx_px']:+.1f} px, " \
                 f"cy {err['cy_px']:+.1f} px"
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)

"""Fisheye vs pinhole: step time, render time, K-only recovery accuracy and equidistant fit residual per model.

    .venv/bin/python bench/bench_fisheye.py [--quick] [--out bench/results/fisheye.json]

- render_ms: synthetic frame render time per camera model at --render-size (fisheye renders through unit rays and
  a cone test for boxes; pinhole through the z = 1 rays and projected rectangles).
- kstep_ms: one K-only step (SelfCalModel forward + backward with true depth and pose given, so the networks do
  not run): the part of a training step that the camera model changes.
- full_step_ms: one full training step (depth + pose nets, forward + backward) at a small size, pinhole vs ds.
- accuracy: K-only LBFGS recovery per model on a synthetic `turns` sequence (true depth = range for fisheye, true
  pose, the image circle measured from the frames by lens_mask_from_images), from a nominal off by --error in fx, fy (+1 / -1 px in cx, cy, +-0.02 in the shape parameters): final
  error in fx %, cx / cy px and each shape parameter %.
- equidistant_fit: RMS residual (px) of the Kannala-Brandt fit of each default 190 degree camera over its valid
  field of view, and of converting that fit back to the native model.
- online (--online): the OnlineCalibrator that `selfcal replay` and the node run, camera_model ds, on a synthetic
  `turns` sequence at --online-size with a 10 % wrong nominal (converted from its equidistant camera_info as the
  node does), replay's schedule, net --online-net: the bundle estimator (the default) with the bundled model's
  depth and with the true depth; the photometric estimator with the bundled model's depth and pose, with
  ground-truth depth and/or pose handed to add_frame (bench/diagnose.py's ablation), and with the fisheye PnP pose
  start switched off (the pose net's motion as the start instead): final fx error %, shape errors, accepted rounds.
  It also times one fine-tuning round, fisheye vs pinhole, at the same net size; measures the bundled model's
  depth AbsRel on fisheye against pinhole images (depth_absrel: why it fails); and runs `selfcal synth
  --camera-model ds` + `selfcal replay --camera-model ds` on a 320x240 bag at net 128x96 and 256x192 (replay_cli).
The machine is shared: the load average is recorded; compare times only within one run.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from measure import results_header  # noqa: E402


def _median_ms(fn, reps: int) -> float:
    fn()                                                    # warm-up
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return round(float(np.median(times)) * 1e3, 2)


def _triplets(seq, targets: list[int]):
    img = torch.from_numpy(seq.images).permute(0, 3, 1, 2).float() / 255
    frames = torch.stack([img[[t - 1, t, t + 1]] for t in targets])
    depth = torch.from_numpy(seq.depth[targets])[:, None]
    pose = {f: torch.from_numpy(np.stack([seq.relative_pose(t, t + f) for t in targets])).float() for f in (-1, 1)}
    return frames, depth, pose


def _nominal(seq, error: float):
    from selfcal_ros.core.cameras.pinhole import PinholeCamera
    from selfcal_ros.core.cameras.fisheye import FisheyeCamera

    if seq.camera_model == "pinhole":
        K = seq.K
        return PinholeCamera(seq.width, seq.height, K[0, 0] * (1 + error), K[1, 1] * (1 + error), K[0, 2] + 1,
                             K[1, 2] - 1)
    c = seq.camera
    shape = [v + (0.02 if i == 0 else -0.02) for i, v in enumerate(c.params[4:])]
    return FisheyeCamera(c.model, c.width, c.height,
                         (c.fx * (1 + error), c.fy * (1 + error), c.cx + 1, c.cy - 1, *shape), c.fov_deg)


def k_only(seq, error: float, max_iter: int) -> dict:
    from selfcal_ros.core.model import ModelConfig, SelfCalModel

    cfg = ModelConfig(camera_model=seq.camera_model, width=seq.width, height=seq.height, scales=(0,),
                      automask=False)
    model = SelfCalModel(cfg, _nominal(seq, error))
    if seq.camera_model != "pinhole":
        # The image circle measured from the frames (as a deployment would), not derived from the off nominal.
        from selfcal_ros.core.cameras.fisheye import lens_mask_from_images
        model.intrinsics.set_lens_mask(lens_mask_from_images(seq.images))
    frames, depth, pose = _triplets(seq, list(range(1, len(seq.images) - 1)))
    opt = torch.optim.LBFGS(model.intrinsics.trainable_parameters(), lr=1.0, max_iter=max_iter,
                            line_search_fn="strong_wolfe", tolerance_change=1e-12)
    evals = [0]

    def closure():
        evals[0] += 1
        opt.zero_grad()
        loss = model(frames, depth=depth, pose=pose)[0]["loss"]
        loss.backward()
        return loss

    t = time.perf_counter()
    opt.step(closure)
    wall = time.perf_counter() - t
    got = model.camera().as_dict()
    true = seq.camera.as_dict() if seq.camera is not None else {"fx": seq.K[0, 0], "fy": seq.K[1, 1],
                                                                  "cx": seq.K[0, 2], "cy": seq.K[1, 2]}
    res = {"fx_pct": round(100 * (got["fx"] / true["fx"] - 1), 3), "cx_px": round(got["cx"] - true["cx"], 3),
           "cy_px": round(got["cy"] - true["cy"], 3), "evals": evals[0], "wall_s": round(wall, 1)}
    for k in list(true)[4:]:
        res[f"{k}_pct"] = round(100 * (got[k] / true[k] - 1), 3)
    return res


def drive(params: dict, seq, gt_depth: bool, gt_pose: bool, pnp: bool = True, loaded=None) -> dict:
    """Replay's schedule over `seq` through calibrator_from_params; true depth / pose given to add_frame when asked.
    pnp=False: no PnP start for the per-triplet poses (the pose net's motion instead)."""
    from unittest import mock

    from selfcal_ros.core.cameras.registry import camera_from_info
    from selfcal_ros.loading import calibrator_from_params

    torch.manual_seed(int(params.get("seed", 0)))
    model = params["camera_model"]
    nominal = camera_from_info(seq.camera_info(nominal=True), model)   # what the bag's equidistant info gives
    cal = calibrator_from_params(params, nominal, loaded=loaded)
    accepted, t0 = 0, time.perf_counter()
    patch = mock.patch("selfcal_ros.core.calib.nets._pnp_motion", lambda t, solve: None) if not pnp \
        else contextlib.nullcontext()
    with patch:
        for i in range(len(seq.images)):
            kept = cal.add_frame(float(seq.stamps[i]), seq.images[i], seq.depth[i] if gt_depth else None,
                                 seq.poses[i] if gt_pose else None)
            if kept and cal.ready() and cal.keyframes_since_round >= params["keyframes_per_round"]:
                accepted += cal.run_round().accepted
        for _ in range(params["idle_rounds"]):
            if cal.ready():
                accepted += cal.run_round().accepted
    pub, true = cal.published.as_dict(), seq.camera.scaled(*cal.image_size).as_dict()
    res = {"fx_pct": round(100 * (pub["fx"] / true["fx"] - 1), 3), "cx_px": round(pub["cx"] - true["cx"], 2),
           "cy_px": round(pub["cy"] - true["cy"], 2), "rounds": cal.rounds, "steps": cal.steps,
           "accepted": accepted, "wall_s": round(time.perf_counter() - t0, 1)}
    res.update({f"{k}_abs": round(pub[k] - true[k], 4) for k in list(true)[4:]})
    return res


def depth_quality(loaded, W: int, H: int, NW: int, NH: int, frames: int = 6) -> dict:
    """Why the bundled model fails on a fisheye: AbsRel of its median-scaled depth against the truth (range for
    ds, inside the image circle; z-depth for pinhole at the size it was trained at), sky excluded."""
    import cv2

    from selfcal_ros.core.calibrator import to_net_tensor
    from selfcal_ros.data.scene import SKY_RANGE_M
    from selfcal_ros.data.synthetic import generate

    mc = loaded.model.config
    res = {}
    for m, (w, h, nw, nh) in (("pinhole", (640, 192, mc.width, mc.height)), ("ds", (W, H, NW, NH))):
        seq = generate("turns", frames=frames, seed=0, width=w, height=h, camera_model=m)
        rel = []
        for i in range(frames):
            x, _ = to_net_tensor(seq.images[i], nw, nh)
            with torch.no_grad():
                pred = loaded.model.predict_depth(x[None])[0, 0].numpy()
            gt = cv2.resize(seq.depth[i], (nw, nh), interpolation=cv2.INTER_NEAREST)
            ok = (gt > 0) & (gt < 0.5 * SKY_RANGE_M) & np.isfinite(pred)
            if m != "pinhole":   # two pixels inside the circle: no rim
                ok &= cv2.erode((gt > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
            s = np.median(gt[ok]) / np.median(pred[ok])
            rel.append(float(np.mean(np.abs(pred[ok] * s - gt[ok]) / gt[ok])))
        res[m] = {"absrel": round(float(np.mean(rel)), 3), "image": f"{w}x{h}", "net": f"{nw}x{nh}"}
    return res


def online(args, out: dict) -> None:
    """The `online` section: ablation of the fisheye replay path, and the round time fisheye vs pinhole."""
    from selfcal_ros.core.calibrator import CalibratorConfig, OnlineCalibrator
    from selfcal_ros.core.cameras.pinhole import PinholeCamera
    from selfcal_ros.data.synthetic import generate
    from selfcal_ros.loading import load_model
    from selfcal_ros.params import defaults

    W, H = (int(x) for x in args.online_size.split("x"))
    NW, NH = (int(x) for x in args.online_net.split("x"))
    params = {**defaults(), "camera_model": "ds", "device": "cpu", "net_width": NW, "net_height": NH}
    seq = generate("turns", frames=args.online_frames, seed=0, width=W, height=H, camera_model="ds",
                   nominal_error=0.10)
    loaded = load_model(params)
    # (true depth, true pose, PnP start, estimator). The bundle estimator always starts from PnP and frees the
    # poses, so it has no pose-net-start or true-pose rows.
    runs = {"bundled model, bundle estimator (default)": (False, False, True, "bundle"),
            "true depth, bundle estimator": (True, False, True, "bundle"),
            "bundled model, photometric (PnP-on-rays + refined pose)": (False, False, True, "photometric"),
            "bundled model, photometric, pose-net start (no PnP)": (False, False, False, "photometric"),
            "true depth, photometric (PnP-on-rays + refined pose)": (True, False, True, "photometric"),
            "true depth and pose, photometric": (True, True, True, "photometric")}
    res = {}
    for name, (d, p, pnp, estimator) in runs.items():
        res[name] = drive({**params, "estimator": estimator}, seq, d, p, pnp, loaded)
        print(name, res[name], flush=True)
    n0 = abs(seq.camera_nominal.fx / seq.camera.fx - 1) * 100
    out["online"] = {"size": args.online_size, "net": args.online_net, "frames": args.online_frames,
                     "camera_model": "ds", "nominal_fx_error_pct": round(n0, 2), "model": loaded.path, "runs": res}

    out["online"]["depth_absrel"] = depth_quality(loaded, W, H, NW, NH)

    # One round's time, fisheye (ds) against pinhole, same net size, same frames (true depth and pose: the
    # round itself, not the depth net), steps_per_round from the defaults.
    times = {}
    pin = generate("turns", frames=8, seed=0, width=W, height=H)
    for m, s in (("pinhole", pin), ("ds", seq)):
        cfg = CalibratorConfig(net_width=NW, net_height=NH, camera_model=m)
        nom = PinholeCamera.from_K(s.K_nominal, W, H) if m == "pinhole" else s.camera_nominal
        cal = OnlineCalibrator(loaded.model, nom, cfg, device="cpu")
        for i in range(8):
            cal.add_frame(float(s.stamps[i]), s.images[i], s.depth[i], s.poses[i])
        cal.run_round()                                            # warm-up (caches)
        t = time.perf_counter()
        cal.run_round()
        times[m] = round((time.perf_counter() - t) / cfg.steps_per_round * 1e3, 1)
    out["online"]["round_ms_per_step"] = times
    out["online"]["replay_cli"] = replay_cli()


def replay_cli(frames: int = 24) -> dict:
    """`selfcal synth --camera-model ds` then `selfcal replay --camera-model ds` (bundled model) at two net sizes."""
    import subprocess
    import tempfile

    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / "ds.mcap"
        cli = [sys.executable, "-m", "selfcal_ros.cli"]
        subprocess.run([*cli, "synth", str(bag), "--camera-model", "ds", "--frames", str(frames), "--width", "320",
                        "--height", "240", "--nominal-error", "0.1"], check=True, capture_output=True)
        for nw, nh in ((128, 96), (256, 192)):
            params, report = Path(tmp) / f"p{nw}.yaml", Path(tmp) / f"r{nw}.json"
            params.write_text(f"recalibrator:\n  ros__parameters:\n    net_width: {nw}\n    net_height: {nh}\n")
            subprocess.run([*cli, "replay", str(bag), "--report", str(report), "--params", str(params),
                            "--camera-model", "ds", "--device", "cpu", "-q"], check=True, capture_output=True)
            r = json.loads(report.read_text())
            e = r["error"]
            res[f"selfcal replay, bundled model, 320x240 bag ({frames} frames), net {nw}x{nh}"] = {
                "fx_pct": round(e["fx_pct"], 3), "cx_px": round(e["cx_px"], 2), "cy_px": round(e["cy_px"], 2),
                "xi_abs": round(e["xi_abs"], 4), "alpha_abs": round(e["alpha_abs"], 4), "rounds": r["rounds"],
                "accepted": sum(g["accepted"] for g in r["gate"]), "wall_s": round(r["wall_s"], 1)}
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer repetitions, one error level")
    p.add_argument("--size", default="256x192", help="K-only / accuracy resolution WxH (default 256x192)")
    p.add_argument("--render-size", default="320x240")
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "fisheye.json"))
    p.add_argument("--online", action="store_true", help="also run the online-calibrator section (minutes)")
    p.add_argument("--only-online", action="store_true", help="only the online section, merged into --out")
    p.add_argument("--online-size", default="640x480")
    p.add_argument("--online-net", default="256x192")
    p.add_argument("--online-frames", type=int, default=40)
    args = p.parse_args(argv)
    if args.only_online:
        torch.set_num_threads(2)
        path = Path(args.out)
        out = json.loads(path.read_text()) if path.is_file() else {}
        online(args, out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(out, indent=2) + "\n")
        print(json.dumps(out["online"], indent=2))
        return 0
    torch.set_num_threads(2)
    torch.manual_seed(0)
    from selfcal_ros.core.cameras.fisheye import FisheyeCamera
    from selfcal_ros.core.model import ModelConfig, SelfCalModel
    from selfcal_ros.data.synthetic import SyntheticRenderer, generate

    W, H = (int(x) for x in args.size.split("x"))
    RW, RH = (int(x) for x in args.render_size.split("x"))
    models = ("pinhole", "ucm", "eucm", "ds")
    reps = 3 if args.quick else 7
    load0 = os.getloadavg()
    out: dict = {**results_header("bench/bench_fisheye.py"), "benchmark": "fisheye camera models vs pinhole",
                 "command": " ".join([".venv/bin/python bench/bench_fisheye.py",
                                      *(argv if argv is not None else sys.argv[1:])]),
                 "size": args.size, "render_size": args.render_size,
                 "render_ms": {}, "kstep_ms": {}, "full_step_ms": {}, "accuracy": {}, "equidistant_fit": {}}

    for m in models:
        r = SyntheticRenderer("turns", 8, 0, RW, RH, camera_model=m)
        out["render_ms"][m] = _median_ms(lambda: r.render(3), reps)

    seqs = {m: generate("turns", frames=5, seed=1, width=W, height=H, camera_model=m) for m in models}
    for m in models:
        seq = seqs[m]
        cfg = ModelConfig(camera_model=m, width=W, height=H, scales=(0,), automask=False)
        model = SelfCalModel(cfg, _nominal(seq, 0.0))
        frames, depth, pose = _triplets(seq, [1, 2, 3])

        def kstep() -> None:
            model.zero_grad()
            model(frames, depth=depth, pose=pose)[0]["loss"].backward()
        out["kstep_ms"][m] = _median_ms(kstep, reps)

    for m in ("pinhole", "ds"):
        seq = generate("turns", frames=3, seed=1, width=128, height=128, camera_model=m)
        model = SelfCalModel(ModelConfig(camera_model=m, width=128, height=128), _nominal(seq, 0.0))
        frames, _, _ = _triplets(seq, [1])

        def full() -> None:
            model.zero_grad()
            model(frames)[0]["loss"].backward()
        out["full_step_ms"][m] = _median_ms(full, max(2, reps // 2))
    out["full_step_size"] = "128x128, batch 1, ResNet-18"

    for err in ((0.02,) if args.quick else (0.02, 0.05)):
        out["accuracy"][f"nominal_error_{err}"] = {m: k_only(seqs[m], err, 40) for m in models}

    for m in models[1:]:
        cam = FisheyeCamera.default(m, 640, 480)
        info, rms = cam.camera_info_and_residual()
        back = FisheyeCamera.from_camera_info(info, m)
        rel = max(abs(a / b - 1) for a, b in zip(back.params, cam.params) if b)
        out["equidistant_fit"][m] = {"size": "640x480", "fov_deg": cam.fov_deg, "params": cam.as_dict(),
                                     "kb_rms_px": float(f"{rms:.3g}"), "back_rms_px": float(f"{back.fit_rms_px:.3g}"),
                                     "back_max_param_rel_err": float(f"{rel:.3g}")}
    if args.online:
        online(args, out)
    out["machine"] = {"logical_cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                      "python": platform.python_version(), "torch": torch.__version__,
                      "load_average_start": [round(x, 2) for x in load0],
                      "load_average_end": [round(x, 2) for x in os.getloadavg()]}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark of selfcal_ros.core on this CPU: training steps, FLOPs efficiency, kornia vs own primitives.

    .venv/bin/python bench/bench_core.py [--out bench/results/core.json] [--threads 2] [--quick]

Steps: "full" = forward + backward + Adam step over depth net, pose net and IntrinsicNet on a batch of triplets;
"pose_K" = depth from the depth net without gradient (frozen), then forward + backward + Adam over pose net and K.
FLOPs of each step come from torch.utils.flop_counter.FlopCounterMode on the meta device; efficiency
= (FLOPs / median step time) / (fp32 GEMM FLOP/s measured in the same run with a large torch.mm).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from selfcal_ros.core.cameras.models import PinholeModel
from selfcal_ros.core.cameras.pinhole import PinholeCamera  # noqa: E402
from selfcal_ros.core.geometry import pinhole_params, warp  # noqa: E402
from selfcal_ros.core.losses import ssim  # noqa: E402
from selfcal_ros.core.model import ModelConfig, SelfCalModel  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from measure import cpu_model, results_header  # noqa: E402


def timed(fn, reps: int, budget_s: float) -> list[float]:
    """Run fn up to `reps` times (at least once) within about `budget_s` seconds; return the durations."""
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < reps and (not times or time.perf_counter() - start < budget_s):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return times


def gemm_flops(n: int = 2048, reps: int = 5) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    return 2 * n ** 3 / statistics.median(timed(lambda: torch.mm(a, b), reps, 1e9))


def make_step(mode: str, layers: int, width: int, height: int, batch: int, device: str = "cpu"):
    """A closure running one optimisation step. On the meta device (shapes only, for FLOP counting) the
    optimizer update is skipped: Adam's elementwise update is not counted by FlopCounterMode anyway."""
    cfg = ModelConfig(encoder_layers=layers, width=width, height=height)
    with torch.device(device):
        model = SelfCalModel(cfg, nominal=PinholeCamera(width, height, 0.58 * width, 1.92 * height,
                                                        width / 2, height / 2))
        frames = torch.rand(batch, 3, 3, height, width)
    update = device != "meta"
    if mode == "full":
        opt = torch.optim.Adam(model.parameter_groups(1e-4, 1e-2))

        def step() -> None:
            opt.zero_grad(set_to_none=True)
            model(frames)[0]["loss"].backward()
            if update:
                opt.step()
    else:
        for p in model.depth_net.parameters():
            p.requires_grad_(False)
        groups = [{"params": list(model.pose_net.parameters()), "lr": 1e-4},
                  {"params": model.intrinsics.trainable_parameters(), "lr": 1e-2}]
        opt = torch.optim.Adam(groups)

        def step() -> None:
            opt.zero_grad(set_to_none=True)
            with torch.no_grad():
                depth = model.predict_depth(frames[:, 1])
            model(frames, depth=depth)[0]["loss"].backward()
            if update:
                opt.step()
    return step


def bench_steps(reps: int, budget_s: float, gemm: float, quick: bool) -> list[dict]:
    rows = []
    sizes = [(320, 96)] if quick else [(320, 96), (640, 192)]
    for mode in ("full", "pose_K"):
        for layers in (18, 50):
            for width, height in sizes:
                for batch in (1, 4):
                    counter = FlopCounterMode(display=False)
                    with counter:
                        make_step(mode, layers, width, height, batch, "meta")()  # FLOPs from shapes alone
                    flops = counter.get_total_flops()
                    step = make_step(mode, layers, width, height, batch)
                    t = time.perf_counter()
                    step()  # warm-up (allocator, oneDNN primitive cache)
                    first = time.perf_counter() - t
                    # A step longer than half the budget is its own sample: the warm-up overhead is small next
                    # to it, and repeating it would not fit the shared machine's time.
                    times = [first] if first > budget_s / 2 else timed(step, reps, budget_s)
                    med = statistics.median(times)
                    row = {"step": mode, "encoder": f"R{layers}", "resolution": f"{height}x{width}", "batch": batch,
                           "median_s": round(med, 4), "reps": len(times), "times_s": [round(t, 4) for t in times],
                           "gflops": round(flops / 1e9, 2), "achieved_gflops_per_s": round(flops / med / 1e9, 2),
                           "efficiency_vs_gemm": round(flops / med / gemm, 4)}
                    print(json.dumps(row), flush=True)
                    rows.append(row)
    return rows


def bench_kornia(reps: int) -> dict:
    """Own SSIM / warp vs kornia's: speed (forward + backward) and numerical agreement."""
    import kornia
    from kornia.geometry.depth import warp_frame_depth

    out: dict = {"kornia_version": kornia.__version__}
    g = torch.Generator().manual_seed(0)
    for b, h, w in ((4, 192, 640), (1, 96, 320)):
        x = torch.rand(b, 3, h, w, generator=g, requires_grad=True)
        y = torch.rand(b, 3, h, w, generator=g)
        key = f"{b}x{h}x{w}"

        def own_ssim() -> None:
            ssim(x, y).mean().backward()

        def k_ssim() -> None:
            kornia.metrics.ssim(x, y, 3).mean().backward()

        t_own = statistics.median(timed(own_ssim, reps, 1e9))
        t_k = statistics.median(timed(k_ssim, reps, 1e9))
        with torch.no_grad():
            diff = (ssim(x, y) - kornia.metrics.ssim(x, y, 3)).abs().max().item()
        out[f"ssim_{key}"] = {"own_s": round(t_own, 4), "kornia_s": round(t_k, 4), "max_abs_diff": diff,
                              "note": "kornia.metrics.ssim uses a Gaussian window (sigma 1.5) and zero/`same` "
                                      "padding; Monodepth2's loss is a 3x3 box window with reflection padding"}
        depth = (torch.rand(b, 1, h, w, generator=g) * 20 + 2).requires_grad_()
        T = torch.eye(4).expand(b, 4, 4).clone()
        T[:, :3, 3] = torch.tensor([0.05, 0.0, 0.5])
        K = torch.tensor([[0.58 * w, 0, w / 2 - 0.5], [0, 1.92 * h, h / 2 - 0.5], [0, 0, 1.0]]).expand(b, 3, 3)
        K = K.clone().requires_grad_()

        def own_warp() -> None:
            warp(x, depth, T, PinholeModel(), pinhole_params(K))[0].mean().backward()

        def k_warp() -> None:
            warp_frame_depth(x, depth, T, K).mean().backward()

        t_own = statistics.median(timed(own_warp, reps, 1e9))
        t_k = statistics.median(timed(k_warp, reps, 1e9))
        with torch.no_grad():
            ours, valid = warp(x, depth, T, PinholeModel(), pinhole_params(K))
            theirs = warp_frame_depth(x, depth, T, K)
            inner = valid.expand_as(ours).clone()
            inner[..., :1, :] = inner[..., -1:, :] = inner[..., :, :1] = inner[..., :, -1:] = False
            d = (ours - theirs)[inner].abs().max().item()
        out[f"warp_{key}"] = {"own_s": round(t_own, 4), "kornia_s": round(t_k, 4), "max_abs_diff_inside": d,
                              "note": "forward+backward; kornia.geometry.depth.warp_frame_depth (zero padding, "
                                      "no validity mask)"}
        print(key, json.dumps({k: v for k, v in out.items() if key in k}), flush=True)
    return out


def machine() -> dict:
    cpu = cpu_model()
    return {"cpu": cpu, "logical_cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(), "torch": torch.__version__, "platform": platform.platform(),
            "load_average_start": os.getloadavg()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "core.json"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--budget-s", type=float, default=60.0, help="stop repeating a configuration after this long")
    ap.add_argument("--quick", action="store_true", help="96x320 only")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    info = machine()
    t0 = time.time()
    gemm = gemm_flops()
    print(f"fp32 GEMM: {gemm / 1e9:.1f} GFLOP/s", flush=True)
    kornia_cmp = bench_kornia(args.reps * 2 + 1)
    rows = bench_steps(args.reps, args.budget_s, gemm, args.quick)
    gemm_end = gemm_flops()
    info["load_average_end"] = os.getloadavg()
    result = {**results_header("bench/bench_core.py"), "machine": info,
              "gemm_gflops_per_s": {"start": round(gemm / 1e9, 2), "end": round(gemm_end / 1e9, 2)},
              "steps": rows, "kornia_vs_own": kornia_cmp, "wall_s": round(time.time() - t0, 1),
              "notes": "medians of up to --reps timed steps after one warm-up step (a step slower than budget/2 is timed once, "
                       "warm-up included); FLOPs counted on the meta device; the machine's 2 cores "
                       "were shared with other jobs (see load averages), so absolute times are pessimistic."}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

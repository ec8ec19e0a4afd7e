"""The learned path's online cost: the time of one learned round (learn_steps gradient steps of the IntrinsicNet
and the pose decoder, 4 triplets each) at two net sizes, as a ratio to this machine's GEMM rate, on the device
given (cpu here; cuda where one is lent).

    python bench/bench_step.py [--device cpu] [--threads 1] [--rounds 8] [--out bench/results/step.json]

The calibrator is the default one (bundled model) over 30 frames of synthetic turns at 640x192; the first two
rounds fill the caches (depth, pose-encoder features) and are not timed.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
from measure import write_results  # noqa: E402


def gemm_flops(device, n: int = 1024, reps: int = 20) -> float:
    """float32 n x n matrix products per second x 2 n^3: the machine's dense rate at the chosen thread count."""
    import torch

    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    a @ b
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(reps):
        a @ b
    if device.type == "cuda":
        torch.cuda.synchronize()
    return 2 * n ** 3 * reps / (time.perf_counter() - t0)


def learned_round_ms(device: str, net: tuple[int, int], rounds: int) -> list[float]:
    """Wall ms of `rounds` learned rounds (calibrator.learning.round) after two warm-up window rounds."""
    import torch

    from selfcal_ros.core.cameras.pinhole import PinholeCamera
    from selfcal_ros.data.synthetic import generate
    from selfcal_ros.loading import calibrator_from_params
    from selfcal_ros.params import defaults

    seq = generate("turns", 30, 4, 640, 192, nominal_error=0.15)
    K = seq.K_nominal
    params = {**defaults(), "device": device, "net_width": net[0], "net_height": net[1]}
    cal = calibrator_from_params(params, PinholeCamera(640, 192, K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    for i, image in enumerate(seq.images):
        cal.add_frame(0.1 * i, image)
    for _ in range(2):
        cal.run_round()
    out = []
    for _ in range(rounds):
        if cal.device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        cal.learning.round(cal.buffer.train(), 0.0, (640, 192))
        if cal.device.type == "cuda":
            torch.cuda.synchronize()
        out.append(1000 * (time.perf_counter() - t0))
    return out


def main() -> int:
    import torch

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the node's default is 1)")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "step.json"))
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    device = torch.device(a.device)
    flops = gemm_flops(device)
    rows = []
    for net in ((320, 96), (640, 192)):
        ms = learned_round_ms(a.device, net, a.rounds)
        med = statistics.median(ms)
        rows.append({"net": list(net), "learn_steps": 4, "round_ms_median": round(med, 1),
                     "round_ms_max": round(max(ms), 1), "step_ms_median": round(med / 4, 1),
                     # how many GEMM FLOPs this machine does in one learned step: a size-free cost
                     "step_in_gemm_gflop": round(med / 4 / 1000 * flops / 1e9, 2)})
        print(rows[-1], flush=True)
    write_results(a.out, "bench/bench_step.py", device=str(device),
                  device_name=torch.cuda.get_device_name(0) if device.type == "cuda" else "cpu",
                  threads=a.threads, gemm_gflops=round(flops / 1e9, 2), rows=rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Training throughput on this machine, and the bundled model's quality on held-back synthetic sequences.

    .venv/bin/python bench/bench_train.py [--steps 3] [--batch 2] [--threads 2] [--out bench/results/train.json]

Speed: median wall time of full training steps (depth + pose + K, Adam) at 96x320 and 192x640 for ResNet-18 and
-50, after one warm-up step; images/s = target frames (triplets) per second. Quality: `selfcal evaluate` of the
bundled model on synthetic seeds the training never saw.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from measure import results_header  # noqa: E402
from selfcal_ros.core.model import ModelConfig, SelfCalModel  # noqa: E402
from selfcal_ros.data.datasets import TripletDataset  # noqa: E402
from selfcal_ros.train.ddp import init_distributed  # noqa: E402
from selfcal_ros.train.loop import LoopConfig, Trainer  # noqa: E402
from selfcal_ros.train.sources import synthetic_clips  # noqa: E402


def time_steps(layers: int, height: int, width: int, batch: int, steps: int, out: Path) -> dict:
    torch.manual_seed(0)
    clips = synthetic_clips(["turns"], [0], batch + 2, width, height)
    ds = TripletDataset(clips, width, height)
    model = SelfCalModel(ModelConfig(encoder_layers=layers, width=width, height=height))
    trainer = Trainer(model, ds, LoopConfig(steps=steps + 1, batch=batch, progress=False), init_distributed("cpu"),
                      out)
    item = next(iter(trainer.loader))
    times = []
    for i in range(steps + 1):
        t0 = time.perf_counter()
        trainer.train_step(item)
        if i:  # the first step pays for allocation and kernel selection
            times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return {"encoder": layers, "height": height, "width": width, "batch": batch, "steps_timed": steps,
            "step_s_median": round(med, 3), "images_per_s": round(batch / med, 3),
            "step_s_all": [round(t, 3) for t in times]}


def evaluate_bundled(seeds: str, frames: int) -> dict | None:
    from selfcal_ros.train import default_model_path

    model = default_model_path()
    if not model.is_file():
        return None
    out = REPO / "bench" / "results" / ".bundled_eval.json"
    cmd = [str(Path(sys.executable).parent / "selfcal"), "evaluate", str(model), "--motions", "turns,mixed",
           "--seeds", seeds, "--frames", str(frames), "--json", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(r.stderr)
    result = json.loads(out.read_text())
    out.unlink()
    result["table"] = r.stdout
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--sizes", default="96x320,192x640")
    p.add_argument("--encoders", default="18,50")
    p.add_argument("--eval-seeds", default="1000-1003")
    p.add_argument("--eval-frames", type=int, default=40)
    p.add_argument("--skip-speed", action="store_true")
    p.add_argument("--out", default=str(REPO / "bench" / "results" / "train.json"))
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    scratch = Path("/tmp/selfcal_bench_train")
    previous = json.loads(Path(args.out).read_text()) if Path(args.out).is_file() else {}
    speed = previous.get("speed", [])
    command = shlex.join([sys.executable.split("/")[-1], *sys.argv])
    speed_command = previous.get("speed_command", previous.get("command")) if args.skip_speed else command
    if not args.skip_speed:
        speed = []
        for size in args.sizes.split(","):
            h, w = (int(x) for x in size.split("x"))
            for layers in (int(e) for e in args.encoders.split(",")):
                row = time_steps(layers, h, w, args.batch, args.steps, scratch)
                print(json.dumps(row), flush=True)
                speed.append(row)
    bundled = evaluate_bundled(args.eval_seeds, args.eval_frames)
    if bundled:
        print(bundled["table"])
    result = {**results_header("bench/bench_train.py"), "command": command, "speed_command": speed_command,
              "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                          "torch_threads": args.threads, "torch": torch.__version__,
                          "load_avg_at_end": os.getloadavg()},
              "speed": speed, "bundled_model": bundled}
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

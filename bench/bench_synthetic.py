"""Synthetic renderer speed on ONE core: median frames/s at 640x192 (the issue asks for >= 30).

    .venv/bin/python bench/bench_synthetic.py [--frames 60] [--out bench/results/synthetic.json]

Pins the process to one CPU and one thread (OpenCV, BLAS) before timing, renders a `turns` sequence frame by
frame and reports the median per-frame rate, by wall clock and by the process's CPU time (the machine may be shared:
the load average is recorded); scene and texture set-up is timed separately, once per seed.
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"                        # before numpy is imported

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from measure import results_header  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=192)
    p.add_argument("--motion", default="turns")
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "synthetic.json"))
    args = p.parse_args(argv)

    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    cv2.setNumThreads(1)
    from selfcal_ros.data.synthetic import SyntheticRenderer

    t0 = time.perf_counter()
    r = SyntheticRenderer(args.motion, args.frames, seed=0, width=args.width, height=args.height)
    setup_s = time.perf_counter() - t0
    r.render(0)                                   # warm caches
    per_frame, cpu = [], []
    for i in range(len(r)):
        t, c = time.perf_counter(), time.process_time()
        r.render(i)
        per_frame.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    per_frame, cpu = np.asarray(per_frame), np.asarray(cpu)
    result = {
        **results_header("bench/bench_synthetic.py"),
        "benchmark": "synthetic renderer, one core",
        "command": " ".join([".venv/bin/python bench/bench_synthetic.py",
                             *(argv if argv is not None else sys.argv[1:])]),
        "width": args.width, "height": args.height, "motion": args.motion, "frames": int(len(per_frame)),
        "median_fps": round(float(1.0 / np.median(per_frame)), 2),
        "p90_frame_ms": round(float(np.percentile(per_frame, 90) * 1e3), 2),
        "median_frame_ms": round(float(np.median(per_frame) * 1e3), 2),
        # CPU time of this (single-threaded, one-core) process per frame: what the frame costs when the core is
        # not shared; wall-clock fps above drops when other jobs share the core.
        "median_fps_cpu_time": round(float(1.0 / np.median(cpu)), 2),
        "setup_s": round(setup_s, 3),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "cpu": platform.processor() or platform.machine(), "cpus_visible": os.cpu_count(),
        "python": platform.python_version(), "numpy": np.__version__, "opencv": cv2.__version__,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

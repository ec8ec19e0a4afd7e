"""Load test of the recalibrator: the node in its own process, fed moving synthetic images at a fixed rate
(default 30 Hz of 1242x375 rgb8) for a duration while it fine-tunes. Samples the node's RSS every second and its
/diagnostics (callback latency, executor lag, queue length and high-water mark, dropped frames, rounds).

  .venv/bin/python bench/bench_load.py [--seconds 600] [--rate 30] [--width 1242 --height 375] [--model CKPT]
                                       [--control] [--out bench/results/load.json] [--node-param name:=value ...]

Goals checked (reported, never asserted here): queue high-water mark <= queue_size (no unbounded queue); RSS
after warm-up flat within 5 % (the peak of each --window seconds, last window against the first); executor lag
(how late the node's 0.5 s watchdog timer fires) below 100 ms; no thread faults. Dropped frames are counted in
two places: lost before the node (middleware, best effort) and dropped by the node's bounded queue (oldest
first). --control repeats the run with no model (no fine-tuning): the lag and the loss the machine and the
middleware cause on their own.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from measure import bench_publisher, results_header  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
RSS_FLAT_PCT = 5.0
LAG_LIMIT_MS = 100.0


def proc_rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def _num(d: dict, key: str, default: float = float("nan")) -> float:
    try:
        return float(d.get(key, default))
    except (TypeError, ValueError):
        return default


def run(seconds: float, rate: float, width: int, height: int, model: str, node_params: list[str],
        warmup_frac: float, domain_id: int, window_s: float = 60.0, reliable: bool = False) -> dict:
    import numpy as np
    import rclpy
    from sensor_msgs.msg import CameraInfo, Image

    from selfcal_ros.data.synthetic import generate

    seq = generate("turns", frames=40, seed=0, width=width, height=height)
    K = seq.K_nominal
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, HOME=tmp, ROS_LOG_DIR=f"{tmp}/log", ROS_DOMAIN_ID=str(domain_id),
                   ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", OMP_WAIT_POLICY="PASSIVE")
        cmd = [str(BIN / "recalibrator"), "--ros-args", "--params-file", str(REPO / "launch_configs" / "default.yaml"),
               "-p", "device:=cpu", "-p", f"calibration_file:={tmp}/cal.yaml", "-p", "diagnostics_period_s:=1.0"]
        if model:
            cmd += ["-p", f"model_path:={model}"]
        for p in node_params:
            cmd += ["-p", p]
        node = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        os.environ.update(ROS_DOMAIN_ID=env["ROS_DOMAIN_ID"], ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
        rclpy.init(domain_id=domain_id)
        pub_node, img_pub, info_pub, diag = bench_publisher("bench_load_publisher", reliable)
        deadline = time.monotonic() + 120
        while img_pub.get_subscription_count() == 0 and time.monotonic() < deadline and node.poll() is None:
            rclpy.spin_once(pub_node, timeout_sec=0.1)
        info = CameraInfo(width=width, height=height, distortion_model="plumb_bob", d=[0.0] * 5,
                          k=[float(x) for x in K.ravel()], r=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                          p=[K[0, 0], 0, K[0, 2], 0, 0, K[1, 1], K[1, 2], 0, 0, 0, 1, 0])
        msgs = [Image(width=width, height=height, encoding="rgb8", step=width * 3, data=im.tobytes())
                for im in seq.images]
        samples, late = [], []
        sent, period, t0 = 0, 1.0 / rate, time.monotonic()
        next_sample = t0
        while time.monotonic() - t0 < seconds and node.poll() is None:
            stamp = 1000.0 + sent * period                       # stream time: increases through the loops
            msg = msgs[sent % len(msgs)]
            msg.header.stamp.sec, msg.header.stamp.nanosec = int(stamp), int(round((stamp % 1) * 1e9)) % 10**9
            if sent % int(max(rate, 1)) == 0:
                info.header.stamp = msg.header.stamp
                info_pub.publish(info)
            img_pub.publish(msg)
            sent += 1
            now = time.monotonic()
            late.append(max(0.0, now - (t0 + sent * period)))   # the publisher itself falling behind
            if now >= next_sample:
                samples.append({"t": round(now - t0, 2), "rss_mb": proc_rss_mb(node.pid),
                                **{k: diag.get(k) for k in ("received", "dropped", "queue", "queue_peak", "rounds",
                                                            "keyframes", "buffer", "callback_ms_max",
                                                            "executor_lag_ms_max", "worker_restarts")}})
                next_sample += 1.0
            while time.monotonic() < t0 + sent * period:
                rclpy.spin_once(pub_node, timeout_sec=max(0.0, t0 + sent * period - time.monotonic()))
        wall = time.monotonic() - t0
        end = time.monotonic() + 3.0                             # the last diagnostics message after the stream
        while time.monotonic() < end:
            rclpy.spin_once(pub_node, timeout_sec=0.1)
        pub_node.destroy_node()
        rclpy.try_shutdown()
        alive = node.poll() is None
        node.send_signal(signal.SIGINT)
        try:
            log, _ = node.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            node.kill()
            log, _ = node.communicate()
    rss = [s["rss_mb"] for s in samples if s["rss_mb"] == s["rss_mb"]]
    warm = max(1, int(len(rss) * warmup_frac))
    post = rss[warm:] or rss
    # RSS rises and falls within every round (a batch of new triplets through the depth net), so "flat" is
    # judged on the envelope: the peak of each window after warm-up, last window against the first.
    win = max(1, int(window_s))
    peaks = [max(post[i:i + win]) for i in range(0, len(post), win)] if post else []
    if len(peaks) > 1 and len(post) % win and len(post) % win < win / 2:
        peaks[-2] = max(peaks[-2:])                            # a short tail window joins the one before
        peaks.pop()
    growth = (peaks[-1] - peaks[0]) / peaks[0] * 100 if peaks else float("nan")
    dev = max(abs(x - post[0]) for x in post) / post[0] * 100 if post else float("nan")
    rss_ref = post[0] if post else float("nan")
    lag_max = max([_num(s, "executor_lag_ms_max", 0.0) for s in samples] + [_num(diag, "executor_lag_ms_max", 0.0)])
    cb_max = max([_num(s, "callback_ms_max", 0.0) for s in samples] + [_num(diag, "callback_ms_max", 0.0)])
    received, dropped = int(_num(diag, "received", 0)), int(_num(diag, "dropped", 0))
    queue_peak, queue_size = int(_num(diag, "queue_peak", -1)), int(_num(diag, "queue_size", -1))
    res = {"seconds": round(wall, 1), "rate_hz": rate, "width": width, "height": height,
           "sent": sent, "sent_rate_hz": round(sent / wall, 2) if wall else 0.0,
           "publisher_late_ms_p99": float(np.percentile(late, 99) * 1e3) if late else float("nan"),
           "received": received, "lost_before_node": sent - received, "dropped_queue": dropped,
           "calibrator_frames": int(_num(diag, "frames", 0)), "keyframes": int(_num(diag, "keyframes", 0)),
           "rounds": int(_num(diag, "rounds", 0)), "steps": int(_num(diag, "steps", 0)),
           "queue_peak": queue_peak, "queue_size": queue_size, "buffer": int(_num(diag, "buffer", 0)),
           "callback_ms_median": _num(diag, "callback_ms_median"), "callback_ms_p99": _num(diag, "callback_ms_p99"),
           "callback_ms_max": cb_max, "decode_ms_median": _num(diag, "decode_ms_median"),
           "decode_ms_p99": _num(diag, "decode_ms_p99"), "executor_lag_ms_p99": _num(diag, "executor_lag_ms_p99"),
           "executor_lag_ms_max": lag_max, "worker_restarts": int(_num(diag, "worker_restarts", 0)),
           "ingest_restarts": int(_num(diag, "ingest_restarts", 0)), "fault": diag.get("fault", ""),
           "state": diag.get("state"), "reason": diag.get("reason"),
           "rss_start_mb": rss[0] if rss else None, "rss_after_warmup_mb": rss_ref,
           "rss_end_mb": rss[-1] if rss else None,
           "rss_peak_mb": max(rss) if rss else None, "rss_window_s": win,
           "rss_window_peaks_mb": [round(x, 1) for x in peaks], "rss_peak_growth_after_warmup_pct": growth,
           "rss_max_swing_after_warmup_pct": dev,
           "warmup_s": samples[warm]["t"] if len(samples) > warm else None,
           "node_alive_at_end": alive, "node_exit_code": node.returncode,
           "node_log_tail": log.splitlines()[-5:], "samples": samples}
    res["goals"] = {"queue_bounded": 0 <= queue_peak <= queue_size,
                    f"rss_flat_within_{RSS_FLAT_PCT:g}pct": bool(abs(growth) <= RSS_FLAT_PCT),
                    f"executor_lag_below_{LAG_LIMIT_MS:g}ms": bool(lag_max < LAG_LIMIT_MS),
                    "no_thread_faults": res["worker_restarts"] == 0 and res["ingest_restarts"] == 0,
                    "node_alive": alive, "fine_tuning_ran": res["rounds"] > 0}
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--rate", type=float, default=30.0)
    ap.add_argument("--width", type=int, default=1242)
    ap.add_argument("--height", type=int, default=375)
    ap.add_argument("--model", default="", help="checkpoint (default: the bundled model)")
    ap.add_argument("--node-param", action="append", default=[], help="extra node parameter name:=value")
    ap.add_argument("--warmup", type=float, default=0.2, help="fraction of the run before RSS is expected flat")
    ap.add_argument("--window", type=float, default=60.0, help="seconds per RSS peak window")
    ap.add_argument("--control", action="store_true",
                    help="also run the node without a model (no fine-tuning) for the same time: the executor lag "
                         "and frame loss the machine and the middleware cause on their own")
    ap.add_argument("--domain-id", type=int, default=90 + os.getpid() % 10)
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "load.json"))
    ap.add_argument("--reliable", action="store_true",
                    help="publish the images reliable (the node's image_reliability auto then subscribes reliable)")
    args = ap.parse_args(argv)
    meta = {**results_header("bench/bench_load.py"), "cpus": os.cpu_count(),
            "loadavg_start": os.getloadavg(), "model": args.model or "bundled default",
            "publisher": "reliable" if args.reliable else "best effort"}
    res = run(args.seconds, args.rate, args.width, args.height, args.model, args.node_param, args.warmup,
              args.domain_id, args.window, args.reliable)
    if args.control:
        ctl = run(args.seconds, args.rate, args.width, args.height, "/nonexistent/model.pt", args.node_param,
                  args.warmup, args.domain_id, args.window)
        res["control_no_fine_tuning"] = {k: v for k, v in ctl.items() if k not in ("samples", "node_log_tail")}
    meta["loadavg_end"] = os.getloadavg()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({**meta, **res}, indent=1))
    summary = {k: res[k] for k in ("seconds", "sent", "received", "lost_before_node", "dropped_queue", "queue_peak",
                                   "rounds", "callback_ms_p99", "executor_lag_ms_max",
                                   "rss_window_peaks_mb", "rss_peak_growth_after_warmup_pct")}
    print(json.dumps(summary))
    print(f"goals: {res['goals']}")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

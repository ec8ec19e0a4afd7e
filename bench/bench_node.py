"""Benchmark of the recalibrator: calibration error against stream time (synthetic turns, 3 seeds x nominal errors
5 / 10 / 20 %), image-callback latency and dropped frames at 10 and 30 Hz of 1242x375 rgb8 while fine-tuning
runs (the node in its own process), and RSS over a long replay.

  .venv/bin/python bench/bench_node.py [--model CKPT] [--parts error,latency,rss] [--out bench/results/node.json]

Results are merged into --out (one key per part) with the command line and the machine's CPU count / load.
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
from measure import bench_publisher, results_header, write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def synth_bag(tmp: Path, motion: str, frames: int, seed: int, error: float) -> Path:
    from selfcal_ros.data.synthetic import generate, write_bag

    bag = tmp / f"{motion}_{seed}_{int(error * 100)}.mcap"
    write_bag(generate(motion, frames=frames, seed=seed, nominal_error=error), bag, overwrite=True)
    return bag


def params_for(model: str) -> dict:
    from selfcal_ros.params import load_params_yaml

    p = load_params_yaml(str(REPO / "launch_configs" / "synthetic.yaml"))
    p["device"] = "cpu"
    if model:
        p["model_path"] = model
    return p


def bench_error(model: str, frames: int, seeds: list[int], errors: list[float]) -> dict:
    """Published-K error after every round, against stream time, per (seed, nominal error)."""
    from selfcal_ros.replay import replay

    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for error in errors:
            for seed in seeds:
                bag = synth_bag(Path(tmp), "turns", frames, seed, error)
                r = replay(bag, params_for(model))
                truth = r["truth"]
                series, pub = [], r["published"][0]
                for g in r["gate"]:
                    pubs = [p for p in r["published"] if p["t"] <= g["t"]]
                    pub = pubs[-1] if pubs else pub
                    series.append({"t": g["t"], "round": g["round"], "accepted": g["accepted"],
                                   "fx_pct": 100 * (pub["fx"] - truth["fx"]) / truth["fx"],
                                   "fy_pct": 100 * (pub["fy"] - truth["fy"]) / truth["fy"],
                                   "cx_px": pub["cx"] - truth["cx"], "cy_px": pub["cy"] - truth["cy"]})
                runs.append({"seed": seed, "nominal_error": error, "frames": r["frames"], "rounds": r["rounds"],
                             "wall_s": r["wall_s"], "final_error": r["error"], "initial_error": r["initial_error"],
                             "accepted": sum(g["accepted"] for g in r["gate"]), "series": series})
                e = r["error"]
                print(f"error: seed {seed} nominal {100 * error:.0f} % -> fx {e['fx_pct']:+.2f} % fy {e['fy_pct']:+.2f} % "
                      f"cx {e['cx_px']:+.2f} px cy {e['cy_px']:+.2f} px ({r['rounds']} rounds, {r['wall_s']:.0f} s)",
                      flush=True)
    return {"frames": frames, "runs": runs}


def bench_decode(n: int = 200) -> dict:
    """The image callback's work (rclpy Image -> RGB array) for 1242x375 rgb8 / bgr8, in this process."""
    import numpy as np
    from sensor_msgs.msg import Image

    from selfcal_ros.data.bags import decode_image

    out = {}
    img = np.random.default_rng(0).integers(0, 255, (375, 1242, 3), dtype=np.uint8)
    for enc in ("rgb8", "bgr8"):
        msg = Image(width=1242, height=375, encoding=enc, step=1242 * 3, data=img.tobytes())
        ts = []
        for _ in range(n):
            t0 = time.perf_counter()
            decode_image(msg)
            ts.append(time.perf_counter() - t0)
        ts = np.array(ts) * 1e3
        out[enc] = {"median_ms": float(np.median(ts)), "p99_ms": float(np.percentile(ts, 99))}
    return out


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds a process has used so far (/proc/PID/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bench_latency(model: str, rates: list[float], seconds: float, transport: str = "", reliable: bool = False
                  ) -> dict:
    """Node in its own process; this process publishes moving 1242x375 rgb8 images + camera_info at each rate
    and reads the node's own callback timing and drop counters from /diagnostics. transport: Fast DDS's
    FASTDDS_BUILTIN_TRANSPORTS for both processes ("" = its default, SHM + UDPv4; a transport mode replaces the
    localhost-only discovery range, which overrides it); reliable: the images published reliable (the node's
    `image_reliability: auto` then subscribes reliable). Also the node's CPU seconds per second of input."""
    import rclpy
    from sensor_msgs.msg import CameraInfo, Image

    from selfcal_ros.data.synthetic import generate

    seq = generate("turns", frames=40, seed=0, width=1242, height=375)
    results = {}
    for rate in rates:
        with tempfile.TemporaryDirectory() as tmp:
            env = dict(os.environ, HOME=tmp, ROS_DOMAIN_ID=str(60 + int(rate)), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
            env.pop("FASTDDS_BUILTIN_TRANSPORTS", None)
            if transport:
                env["FASTDDS_BUILTIN_TRANSPORTS"] = transport
                env.pop("ROS_AUTOMATIC_DISCOVERY_RANGE")    # LOCALHOST configures the transports itself
            os.environ.pop("FASTDDS_BUILTIN_TRANSPORTS", None)
            for k in ("FASTDDS_BUILTIN_TRANSPORTS", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
                os.environ.pop(k, None)
                if k in env:
                    os.environ[k] = env[k]
            cmd = [str(BIN / "recalibrator"), "--ros-args", "--params-file", str(REPO / "launch_configs" / "synthetic.yaml"),
                   "-p", "device:=cpu", "-p", f"calibration_file:={tmp}/c.yaml", "-p", "diagnostics_period_s:=0.5"]
            if model:
                cmd += ["-p", f"model_path:={model}"]
            node = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            os.environ["ROS_DOMAIN_ID"] = env["ROS_DOMAIN_ID"]
            rclpy.init()
            pub_node, img_pub, info_pub, diag = bench_publisher("bench_publisher", reliable)
            deadline = time.monotonic() + 60
            while img_pub.get_subscription_count() == 0 and time.monotonic() < deadline:
                rclpy.spin_once(pub_node, timeout_sec=0.1)
            K = seq.K
            info = CameraInfo(width=1242, height=375, distortion_model="plumb_bob", d=[0.0] * 5,
                              k=list(K.ravel()), r=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                              p=[K[0, 0], 0, K[0, 2], 0, 0, K[1, 1], K[1, 2], 0, 0, 0, 1, 0])
            sent, t0, cpu0 = 0, time.monotonic(), _cpu_s(node.pid)
            period = 1.0 / rate
            rounds_start = None
            while time.monotonic() - t0 < seconds:
                i = sent % len(seq.images)
                stamp = t0 + sent * period
                msg = Image(width=1242, height=375, encoding="rgb8", step=1242 * 3, data=seq.images[i].tobytes())
                msg.header.stamp.sec, msg.header.stamp.nanosec = int(stamp), int((stamp % 1) * 1e9)
                info.header.stamp = msg.header.stamp
                info_pub.publish(info)
                img_pub.publish(msg)
                sent += 1
                if rounds_start is None and diag.get("rounds", "0") != "0":
                    rounds_start = time.monotonic() - t0
                while time.monotonic() < t0 + sent * period:
                    rclpy.spin_once(pub_node, timeout_sec=max(0.0, t0 + sent * period - time.monotonic()))
            cpu_share = (_cpu_s(node.pid) - cpu0) / (time.monotonic() - t0)
            end = time.monotonic() + 2.0
            while time.monotonic() < end:
                rclpy.spin_once(pub_node, timeout_sec=0.1)
            pub_node.destroy_node()
            rclpy.shutdown()
            node.send_signal(signal.SIGINT)
            node.wait(timeout=60)
            res = {"rate_hz": rate, "seconds": seconds, "sent": sent, "received": int(diag.get("received", 0)),
                   "calibrator_frames": int(diag.get("frames", 0)),
                   "dropped_queue": int(diag.get("dropped", 0)), "rounds": int(diag.get("rounds", 0)),
                   "callback_ms_median": float(diag.get("callback_ms_median", "nan")),
                   "callback_ms_p99": float(diag.get("callback_ms_p99", "nan")),
                   "decode_ms_median": float(diag.get("decode_ms_median", "nan")),
                   "decode_ms_p99": float(diag.get("decode_ms_p99", "nan")),
                   "first_round_s": rounds_start, "transport": transport or "default (SHM + UDPv4)",
                   "publisher": "reliable" if reliable else "best effort", "node_qos": diag.get("image_qos", ""),
                   "node_cpu_s_per_s": round(cpu_share, 3)}
            res["lost_before_node"] = sent - res["received"]      # "received" counts the queue's drops too
            print(f"latency: {res}", flush=True)
            results[f"{int(rate)}hz"] = res
    return results


def bench_rss(model: str, frames: int) -> dict:
    """RSS after every round of a long replay (a bounded buffer should keep it flat)."""
    from selfcal_ros.core.cameras.pinhole import PinholeCamera
    from selfcal_ros.data.bags import read_camera_info, read_frames
    from selfcal_ros.loading import calibrator_from_params

    with tempfile.TemporaryDirectory() as tmp:
        bag = synth_bag(Path(tmp), "mixed", frames, 3, 0.1)
        params = params_for(model)
        cal = calibrator_from_params(params, PinholeCamera.from_camera_info(read_camera_info(bag)))
        series = [{"frame": 0, "rss_mb": rss_mb()}]
        t0 = time.perf_counter()
        for i, fr in enumerate(read_frames(bag)):
            if cal.add_frame(fr.stamp, fr.image) and cal.ready() and cal.keyframes_since_round >= 2:
                cal.run_round()
                series.append({"frame": i + 1, "rss_mb": rss_mb(), "triplets": len(cal.buffer)})
    rss = [s["rss_mb"] for s in series]
    out = {"frames": frames, "rounds": cal.rounds, "wall_s": time.perf_counter() - t0, "rss_start_mb": rss[0],
           "rss_peak_mb": max(rss), "rss_end_mb": rss[-1],
           "rss_second_half_growth_mb": rss[-1] - rss[len(rss) // 2], "series": series}
    print(f"rss: start {rss[0]:.0f} MB peak {max(rss):.0f} MB end {rss[-1]:.0f} MB ({cal.rounds} rounds)", flush=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="", help="checkpoint (default: the bundled model)")
    ap.add_argument("--parts", default="error,latency,rss")
    ap.add_argument("--frames", type=int, default=60, help="frames per synthetic turns bag (error part)")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--errors", default="0.05,0.10,0.20")
    ap.add_argument("--latency-seconds", type=float, default=30.0)
    ap.add_argument("--rss-frames", type=int, default=400)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rates", default="10,30")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "node.json"))
    ap.add_argument("--transports", default="best_effort:,reliable:,best_effort:LARGE_DATA",
                    help="transport part: PUBLISHER_QOS:FASTDDS_BUILTIN_TRANSPORTS pairs, comma-separated "
                    "(best_effort | reliable; an empty transport = Fast DDS's default)")
    ap.add_argument("--transport-out", default=str(REPO / "bench" / "results" / "transport.json"))
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    results = json.loads(out.read_text()) if out.exists() else {}
    parts = args.parts.split(",")
    meta = {**results_header("bench/bench_node.py"), "cpus": os.cpu_count(), "loadavg_start": os.getloadavg(),
            "model": args.model or "bundled default"}
    if "error" in parts:
        results["error_vs_time"] = {**meta, **bench_error(args.model, args.frames, [int(s) for s in args.seeds.split(",")],
                                                          [float(e) for e in args.errors.split(",")])}
    if "latency" in parts:
        results["callback"] = {**meta, "rmw": "rmw_fastrtps_cpp, default transports",
                               "decode_1242x375": bench_decode(),
                               "node": bench_latency(args.model, [float(r) for r in args.rates.split(",")],
                                                     args.latency_seconds)}
    if "transport" in parts:       # where the frames are lost: publisher QoS x Fast DDS builtin transports
        rates = [float(r) for r in args.rates.split(",")]
        runs = {}
        for config in args.transports.split(","):
            reliable, _, transport = config.partition(":")
            runs[config] = bench_latency(args.model, rates, args.latency_seconds, transport, reliable == "reliable")
        write_results(args.transport_out, "bench/bench_node.py", model=args.model or "bundled default",
                      node_qos="image_reliability auto (default): best effort, reliable once every publisher is",
                      runs=runs)
    if "rss" in parts:
        results["rss"] = {**meta, **bench_rss(args.model, args.rss_frames)}
    # The file's commit (what report.py checks) only when every section was measured at the same one
    results.pop("commit", None)
    commits = {sec.get("commit") for sec in results.values() if isinstance(sec, dict)}
    if len(commits) == 1 and None not in commits:
        results = {"commit": commits.pop(), **results}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

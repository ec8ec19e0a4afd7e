"""The live demo: synthetic bag -> `selfcal play` -> `recalibrator` (own process) -> calibrated CameraInfo.

Used by `selfcal demo` and by test/test_node_live.py, so the README's main command is what the test checks.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.errors import UserError

STALL_S = 20.0   # no round running and none ended for this long, after the stream: the node stopped running rounds


def _bin(name: str) -> str:
    """The console script next to this interpreter (venv / colcon install), else from PATH."""
    here = Path(sys.executable).parent / name
    return str(here) if here.exists() else name


def _error(cam: PinholeCamera, truth: PinholeCamera) -> dict[str, float]:
    return {"fx_pct": 100 * (cam.fx - truth.fx) / truth.fx, "fy_pct": 100 * (cam.fy - truth.fy) / truth.fy,
            "cx_px": cam.cx - truth.cx, "cy_px": cam.cy - truth.cy}


def _fmt(cam: PinholeCamera) -> str:
    return f"fx {cam.fx:8.2f}  fy {cam.fy:8.2f}  cx {cam.cx:7.2f}  cy {cam.cy:7.2f}  ({cam.width}x{cam.height})"


def run_live_demo(out: Path, frames: int = 80, seed: int = 0, nominal_error: float = 0.15, idle_rounds: int = 20,
                  timeout: float = 240.0, model: str = "", params: dict[str, str] | None = None,
                  log: Callable[[str], None] = print, env: dict[str, str] | None = None) -> dict[str, Any]:
    """Run the whole live pipeline; returns {"nominal", "truth", "calibrated", "error", "nominal_error", ...}."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo

    from selfcal_ros.data.bags import INFO_TOPIC, TRUTH_TOPIC, read_camera_info
    from selfcal_ros.data.synthetic import generate, write_bag
    from selfcal_ros.ros_convert import camera_info_to_dict

    t_start = time.monotonic()
    env = dict(env or os.environ)
    env.setdefault("HOME", str(out.resolve()))
    out.mkdir(parents=True, exist_ok=True)
    bag = out / "turns.mcap"
    log(f"[1/4] synthesising {frames} frames of `turns` with a {100 * nominal_error:.0f} % wrong nominal K -> {bag}")
    write_bag(generate("turns", frames=frames, seed=seed, nominal_error=nominal_error), bag, overwrite=True)
    nominal = PinholeCamera.from_camera_info(read_camera_info(bag, INFO_TOPIC))
    truth = PinholeCamera.from_camera_info(read_camera_info(bag, TRUTH_TOPIC))

    calib = out / "calibration.yaml"
    calib.unlink(missing_ok=True)  # a demo starts from the nominal, not from a previous run
    overrides = {"calibration_file": str(calib), "idle_rounds": str(idle_rounds), **(params or {})}
    if model:
        overrides["model_path"] = model
    node_cmd = [_bin("recalibrator"), "--ros-args", *[a for k, v in overrides.items() for a in ("-p", f"{k}:={v}")]]
    log("[2/4] starting the recalibrator node: " + " ".join(node_cmd))
    node_log = open(out / "node.log", "w")
    node = subprocess.Popen(node_cmd, env=env, stdout=node_log, stderr=subprocess.STDOUT)
    play = None
    received: list[PinholeCamera] = []
    diag: dict[str, str] = {}
    rclpy.init(args=["--ros-args", "-r", "__node:=selfcal_demo"])
    listener = rclpy.create_node("selfcal_demo")
    try:
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        listener.create_subscription(CameraInfo, "/camera/camera_info_calibrated",
                                     lambda m: received.append(PinholeCamera.from_camera_info(camera_info_to_dict(m))),
                                     latched)

        def on_diag(msg: DiagnosticArray) -> None:
            for s in msg.status:
                if s.name.startswith("recalibrator"):
                    diag.clear()
                    diag.update({kv.key: kv.value for kv in s.values})

        listener.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
        play_cmd = [_bin("selfcal"), "play", str(bag), "--wait-subscribers", "1", "--wait-topic", "/camera/image_raw",
                    "--wait-timeout", "120"]
        log("[3/4] playing the bag: " + " ".join(play_cmd))
        play = subprocess.Popen(play_cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        deadline = t_start + timeout
        rounds_at_end = None
        last_print = 0.0
        last_rounds, last_change = -1, time.monotonic()
        while time.monotonic() < deadline:
            rclpy.spin_once(listener, timeout_sec=0.2)
            if node.poll() is not None:
                raise UserError(f"the node exited with code {node.returncode}; see {out / 'node.log'}")
            rounds = int(diag.get("rounds", "0"))
            if play.poll() is not None and rounds_at_end is None:
                if play.returncode != 0:
                    raise UserError(f"selfcal play failed: {play.stderr.read().strip()[-300:]}")
                rounds_at_end = rounds
            if time.monotonic() - last_print > 10 and diag:
                last_print = time.monotonic()
                log(f"      t {time.monotonic() - t_start:5.0f} s  rounds {rounds:3d}  accepted {diag.get('accepted')}  "
                    f"{diag.get('reason', '')[:110]}")
            if rounds != last_rounds or float(diag.get("round_running_s", "0")) > 0:
                last_rounds, last_change = rounds, time.monotonic()
            # Done once the node has had its idle rounds after the stream ended, or has stopped running rounds:
            # none running and none ended for 20 s (a round in progress, however long, is not a stop).
            if rounds_at_end is not None and (rounds > rounds_at_end + idle_rounds
                                              or (rounds > 0 and time.monotonic() - last_change > STALL_S)):
                break
        else:
            log(f"      stopped at the {timeout:.0f} s limit")
    finally:
        if play is not None and play.poll() is None:
            play.send_signal(signal.SIGINT)
            play.wait(timeout=30)
        node.send_signal(signal.SIGINT)
        try:
            node.wait(timeout=60)
        except subprocess.TimeoutExpired:
            node.kill()
        node_log.close()
        listener.destroy_node()
        rclpy.try_shutdown()
    if not received:
        raise UserError(f"no calibration was published on /camera/camera_info_calibrated; see {out / 'node.log'}")
    cal = received[-1].scaled(truth.width, truth.height)
    result = {"nominal": nominal.as_dict(), "truth": truth.as_dict(), "calibrated": cal.as_dict(),
              "image_size": [received[-1].width, received[-1].height],
              "error": _error(cal, truth), "nominal_error": _error(nominal, truth), "published": len(received),
              "rounds": int(diag.get("rounds", "0")), "accepted": int(diag.get("accepted", "0")),
              "dropped": int(diag.get("dropped", "0")), "reason": diag.get("reason", ""),
              "wall_s": time.monotonic() - t_start}
    e, n = result["error"], result["nominal_error"]
    log("[4/4] result")
    log(f"  nominal     {_fmt(nominal)}")
    log(f"  calibrated  {_fmt(cal)}")
    log(f"  truth       {_fmt(truth)}")
    log(f"  error       fx {e['fx_pct']:+6.2f} %  fy {e['fy_pct']:+6.2f} %  cx {e['cx_px']:+6.2f} px  cy {e['cy_px']:+6.2f} px"
        f"   (nominal: fx {n['fx_pct']:+.1f} %  fy {n['fy_pct']:+.1f} %  cx {n['cx_px']:+.1f} px  cy {n['cy_px']:+.1f} px)")
    log(f"  {result['rounds']} rounds, {result['accepted']} accepted, {result['dropped']} frames dropped, "
        f"{result['wall_s']:.0f} s; last gate decision: {result['reason']}")
    return result

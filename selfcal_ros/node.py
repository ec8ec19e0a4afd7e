"""`recalibrator`: the ROS 2 node. A thin adapter: messages <-> core, parameters, services, diagnostics.

All calibration logic lives in `selfcal_ros.core.calibrator.OnlineCalibrator` (the same engine `selfcal replay`
runs). Threads: the executor runs the callbacks (image callbacks only decode and enqueue), an ingest thread feeds
queued frames to the calibrator (keyframe selection), a worker thread runs fine-tuning rounds.
"""
from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from sensor_msgs.srv import SetCameraInfo
from std_srvs.srv import Trigger

from selfcal_ros.errors import UserError

NODE_NAME = "recalibrator"
IMAGE_TOPIC = "/camera/image_raw"
COMPRESSED_TOPIC = "/camera/image_raw/compressed"
INFO_TOPIC = "/camera/camera_info"
CALIBRATED_TOPIC = "/camera/camera_info_calibrated"




class FrameQueue:
    """Bounded FIFO of decoded frames between the image callback and the ingest thread; when full the *oldest*
    frame is dropped (the newest motion matters most) and counted."""

    def __init__(self, size: int) -> None:
        self.items: deque = deque()
        self.size = size
        self.dropped = 0
        self.cond = threading.Condition()

    def put(self, item: Any) -> None:
        with self.cond:
            while len(self.items) >= self.size:
                self.items.popleft()
                self.dropped += 1
            self.items.append(item)
            self.cond.notify()

    def get(self, timeout: float) -> Any | None:
        with self.cond:
            if not self.items:
                self.cond.wait(timeout)
            return self.items.popleft() if self.items else None


def default_calibration_file(camera_name: str) -> Path:
    return Path(os.environ.get("HOME", ".")) / ".ros" / "selfcal_ros" / f"{camera_name}.yaml"


class RecalibratorNode(Node):
    """Parameters are declared in __init__ (so --print-config needs no model); start() loads the model, resumes a
    persisted calibration and starts the subscriptions, services and threads."""

    def __init__(self, name: str = NODE_NAME) -> None:
        super().__init__(name)
        from selfcal_ros.ros_params import declare_all, make_set_callback

        self.params: dict[str, Any] = declare_all(self)
        self.add_on_set_parameters_callback(make_set_callback(self._on_params))
        self.calibrator = None
        self.nominal = None            # PinholeCamera from /camera/camera_info (or the resumed file)
        self.nominal_info: dict | None = None
        self.start_camera = None       # resumed / externally set calibration, used when the calibrator is built
        self.published = None          # PinholeCamera last published
        self.state, self.reason, self.confidence, self.last_loss = "waiting for camera_info", "", 0.0, float("nan")
        self.accepted = 0
        self.frame_id, self.last_stamp = "", None
        self.latencies: deque[float] = deque(maxlen=2000)   # image-callback seconds (bench + diagnostics)
        self.decode_times: deque[float] = deque(maxlen=2000)  # image decoding on the ingest thread
        self.decode_errors = 0
        self.received = 0              # image messages that reached the callback
        self._warned: set[str] = set()
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.queue = FrameQueue(self.params["queue_size"])

    # -- set-up ----------------------------------------------------------------------------------------------
    def start(self) -> None:
        self.calib_file = Path(self.params["calibration_file"] or default_calibration_file(self.params["camera_name"]))
        self._load_model()
        self._resume()
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pub_info = self.create_publisher(CameraInfo, CALIBRATED_TOPIC, latched)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(Image, IMAGE_TOPIC, self._on_image, qos_profile_sensor_data)
        self.create_subscription(CompressedImage, COMPRESSED_TOPIC, self._on_compressed, qos_profile_sensor_data)
        # camera_info drivers publish with either QoS; best effort receives from both.
        self.create_subscription(CameraInfo, INFO_TOPIC, self._on_info, qos_profile_sensor_data)
        services = MutuallyExclusiveCallbackGroup()
        self.create_service(Trigger, "~/reset", self._srv_reset, callback_group=services)
        self.create_service(Trigger, "~/save", self._srv_save, callback_group=services)
        self.create_service(SetCameraInfo, "set_camera_info", self._srv_set_camera_info, callback_group=services)
        self.create_timer(self.params["diagnostics_period_s"], self._publish_diagnostics)
        if self.published is not None:
            self._publish(self.published)  # downstream has a calibration from the first moment
        for target in (self._ingest_loop, self._worker_loop):
            t = threading.Thread(target=target, name=target.__name__, daemon=True)
            t.start()
            self._threads.append(t)
        self.get_logger().info(f"calibration file {self.calib_file}")

    def _load_model(self) -> None:
        """Load the checkpoint at start-up (fails early, one line); the calibrator is built from it once a
        camera is known."""
        from selfcal_ros.core.calibrator import load_model
        from selfcal_ros.train import default_model_path

        self.loaded = None
        if not self.params["model_path"] and not default_model_path().is_file():
            # An install without the bundled model still serves the nominal / persisted K downstream.
            self.get_logger().error(f"bundled default model missing ({default_model_path()}): publishing the "
                                    "nominal calibration only, no recalibration (set model_path)")
            return
        self.loaded = load_model(self.params)
        self.get_logger().info(f"model {self.loaded.path} on {self.loaded.device}")

    def _resume(self) -> None:
        """A persisted calibration becomes the starting and published K; a corrupt one is set aside."""
        from selfcal_ros.core.camera import PinholeCamera, read_camera_info_yaml

        if not self.calib_file.is_file():
            return
        try:
            info = read_camera_info_yaml(self.calib_file)
            cam = PinholeCamera.from_camera_info(info)
        except UserError as e:
            bad = self.calib_file.with_name(self.calib_file.name + ".corrupt")
            os.replace(self.calib_file, bad)
            self.get_logger().warning(f"calibration file unusable ({e}); starting from the nominal K, file kept as {bad}")
            return
        self.start_camera = self.published = cam
        self.nominal_info = {k: info[k] for k in ("d", "distortion_model")}
        self.state = "resumed"
        self.get_logger().info(f"resumed calibration from {self.calib_file}: {_fmt(cam)}")

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=30)

    # -- callbacks (executor threads; no calibration work here) ----------------------------------------------
    def _on_image(self, msg: Image) -> None:
        from selfcal_ros.data.bags import decode_image

        self._enqueue(msg, decode_image)

    def _on_compressed(self, msg: CompressedImage) -> None:
        from selfcal_ros.data.bags import decode_compressed

        self._enqueue(msg, decode_compressed)

    def _enqueue(self, msg: Any, decode) -> None:
        """Only enqueue: decoding (a BGR swap or a JPEG decode of 1242x375 costs milliseconds) happens on the
        ingest thread, so the executor is back for the next message in microseconds."""
        t0 = time.perf_counter()
        self.received += 1
        self.queue.put((msg, decode))
        self.latencies.append(time.perf_counter() - t0)

    def _on_info(self, msg: CameraInfo) -> None:
        from selfcal_ros.core.camera import PinholeCamera
        from selfcal_ros.ros_convert import camera_info_to_dict

        info = camera_info_to_dict(msg)
        try:
            cam = PinholeCamera.from_camera_info(info)
        except UserError as e:
            self._warn_once(f"ignoring nominal camera_info: {e}")
            return
        with self._lock:
            if self.nominal == cam:
                return
            first = self.nominal is None
            self.nominal, self.nominal_info = cam, info
            if self.calibrator is not None:
                self.calibrator.set_nominal(cam)
                self.get_logger().info(f"nominal camera_info changed: {_fmt(cam)} (bounds follow it)")
                return
            if self.published is None:
                self.published = cam
                self.state = "nominal"
        if first:
            self.get_logger().info(f"nominal camera_info: {_fmt(cam)}")
            self._publish(self.published)

    def _on_params(self, updates: dict[str, Any]) -> None:
        self.params.update(updates)
        if self.calibrator is not None:
            self.calibrator.set_option(**updates)
        if "queue_size" in updates:
            self.queue.size = updates["queue_size"]

    # -- threads ---------------------------------------------------------------------------------------------
    def _ensure_calibrator(self) -> bool:
        with self._lock:
            if self.calibrator is not None:
                return True
            nominal = self.nominal or self.start_camera
            if nominal is None or self.loaded is None:
                return False
            from selfcal_ros.core.calibrator import calibrator_from_params

            self.calibrator = calibrator_from_params(self.params, nominal, self.start_camera, self.loaded)
            self.state = "collecting"
            return True

    def _ingest_loop(self) -> None:
        from selfcal_ros.ros_convert import stamp_to_sec

        while not self._stop.is_set():
            item = self.queue.get(timeout=0.2)
            if item is None:
                continue
            msg, decode = item
            try:
                t0 = time.perf_counter()
                image = decode(msg)
                self.decode_times.append(time.perf_counter() - t0)
            except UserError as e:
                self.decode_errors += 1
                self._warn_once(f"dropping image: {e}")
                continue
            stamp, frame_id = stamp_to_sec(msg.header.stamp), str(msg.header.frame_id)
            try:
                if not self._ensure_calibrator():
                    if self.loaded is not None:
                        self._warn_once(f"waiting for {INFO_TOPIC} (no nominal calibration yet): images are skipped")
                    continue
                before = self.calibrator.image_size
                self.calibrator.add_frame(stamp, image)
                self.frame_id, self.last_stamp = frame_id, stamp
            except UserError as e:
                self._warn_once(f"frame skipped: {e}")
                continue
            except Exception as e:  # noqa: BLE001 - the node stays alive whatever one frame does
                self.get_logger().error(f"frame skipped: {type(e).__name__}: {e}")
                continue
            for note in self.calibrator.pop_events():
                self.get_logger().warning(note)
            if before != self.calibrator.image_size:
                self._publish(self.calibrator.published)  # K at the new image resolution

    def _worker_loop(self) -> None:
        idle = 0
        while not self._stop.is_set():
            cal = self.calibrator
            if cal is None or not cal.ready() or (cal.keyframes_since_round == 0 and idle >= self.params["idle_rounds"]):
                self._stop.wait(0.1)
                continue
            idle = 0 if cal.keyframes_since_round > 0 else idle + 1
            try:
                est = cal.run_round()
            except Exception as e:  # noqa: BLE001 - keep publishing the last good K
                self.get_logger().error(f"round failed: {type(e).__name__}: {e}")
                self._stop.wait(1.0)
                continue
            self._on_estimate(est)

    def _on_estimate(self, est) -> None:
        with self._lock:
            self.reason, self.confidence, self.last_loss = est.reason, est.confidence, est.loss
            self.state = "calibrated" if self.accepted or est.accepted else "calibrating"
        if est.accepted:
            self.accepted += 1
            self.get_logger().info(f"round {est.round}: {est.reason}; K {_fmt(est.published)}")
            self._publish(est.published, est.stamp)
            self._persist(est.published)
        else:
            self.get_logger().debug(f"round {est.round}: {est.reason}")

    # -- output ----------------------------------------------------------------------------------------------
    def _distortion(self) -> tuple[list[float], str]:
        info = self.nominal_info or {}
        return list(info.get("d") or [0.0] * 5), str(info.get("distortion_model") or "plumb_bob")

    def _publish(self, cam, stamp: float | None = None) -> None:
        """CameraInfo at the incoming image resolution; header of the newest image used (now before any image)."""
        from selfcal_ros.ros_convert import dict_to_camera_info, sec_to_stamp

        cal = self.calibrator
        if cal is not None and cal.image_size is not None and (cam.width, cam.height) != cal.image_size:
            cam = cam.scaled(*cal.image_size)
        d, model = self._distortion()
        t = stamp if stamp is not None else self.last_stamp
        msg = dict_to_camera_info(cam.to_camera_info(d, model), sec_to_stamp(t) if t is not None else
                                  self.get_clock().now().to_msg(), self.frame_id)
        with self._lock:
            self.published = cam
        self.pub_info.publish(msg)

    def _persist(self, cam) -> bool:
        d, model = self._distortion()
        try:
            cam.save_yaml(self.calib_file, self.params["camera_name"], d, model)
            return True
        except (OSError, UserError) as e:
            self.get_logger().error(f"cannot save calibration to {self.calib_file}: {e}")
            return False

    def _publish_diagnostics(self) -> None:
        cal = self.calibrator
        lat = np.array(self.latencies) * 1e3 if self.latencies else np.array([float("nan")])
        dec = np.array(self.decode_times) * 1e3 if self.decode_times else np.array([float("nan")])
        values = {"state": self.state, "confidence": f"{self.confidence:.3f}", "reason": self.reason,
                  "rounds": str(cal.rounds if cal else 0), "steps": str(cal.steps if cal else 0),
                  "loss": f"{self.last_loss:.5f}", "accepted": str(self.accepted),
                  "received": str(self.received), "frames": str(cal.frames_seen if cal else 0), "keyframes": str(cal.keyframes if cal else 0),
                  "dropped": str(self.queue.dropped), "decode_errors": str(self.decode_errors),
                  "callback_ms_median": f"{np.median(lat):.3f}", "callback_ms_p99": f"{np.percentile(lat, 99):.3f}",
                  "decode_ms_median": f"{np.median(dec):.3f}", "decode_ms_p99": f"{np.percentile(dec, 99):.3f}"}
        if self.published is not None:
            values.update({k: f"{v:.3f}" for k, v in self.published.as_dict().items()})
        level = DiagnosticStatus.OK if self.published is not None else DiagnosticStatus.WARN
        status = DiagnosticStatus(level=level, name=f"{self.get_name()}: calibration", hardware_id=self.frame_id,
                                  message=self.reason or self.state,
                                  values=[KeyValue(key=k, value=v) for k, v in values.items()])
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(arr)

    def _warn_once(self, text: str) -> None:
        """Bad input is logged once per distinct message, so a broken stream does not flood the log."""
        if text not in self._warned:
            self._warned.add(text)
            self.get_logger().warning(text)

    # -- services --------------------------------------------------------------------------------------------
    def _srv_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        with self._lock:
            nominal = self.nominal or self.start_camera
        if nominal is None:
            response.success, response.message = False, "no nominal calibration known yet"
            return response
        if self.calibrator is not None:
            self.calibrator.reset(nominal)
        self.start_camera = None
        self.accepted, self.state, self.reason, self.confidence = 0, "nominal", "reset to the nominal K", 0.0
        self._publish(nominal)
        self.calib_file.unlink(missing_ok=True)  # a restart must not resume what was just reset
        response.success, response.message = True, f"reset to the nominal K {_fmt(nominal)}"
        return response

    def _srv_save(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        cam = self.published
        if cam is None:
            response.success, response.message = False, "no calibration to save yet"
        else:
            response.success = self._persist(cam)
            response.message = f"saved {_fmt(cam)} to {self.calib_file}" if response.success else "save failed"
        return response

    def _srv_set_camera_info(self, request: SetCameraInfo.Request,
                             response: SetCameraInfo.Response) -> SetCameraInfo.Response:
        from selfcal_ros.core.camera import PinholeCamera
        from selfcal_ros.ros_convert import camera_info_to_dict

        info = camera_info_to_dict(request.camera_info)
        try:
            cam = PinholeCamera.from_camera_info(info)
        except UserError as e:
            response.success, response.status_message = False, f"refused: {e}"
            return response
        with self._lock:
            self.nominal_info = info
            if self.calibrator is not None:
                self.calibrator.set_reference(cam)
            else:
                self.start_camera = cam
                self.nominal = self.nominal or cam
        self.state, self.reason, self.confidence = "reference", "external calibration set as the reference", 1.0
        self._publish(cam)
        ok = self._persist(cam)
        response.success = ok
        response.status_message = f"reference set to {_fmt(cam)}" + ("" if ok else " (not persisted)")
        return response


def _fmt(cam) -> str:
    return f"{cam.width}x{cam.height} fx {cam.fx:.2f} fy {cam.fy:.2f} cx {cam.cx:.2f} cy {cam.cy:.2f}"


def _parse_cli(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="recalibrator",
        description="Online self-supervised camera recalibration node. Subscribes /camera/image_raw, "
        "/camera/image_raw/compressed and /camera/camera_info; publishes /camera/camera_info_calibrated and "
        "/diagnostics. ROS arguments go after --ros-args (e.g. --ros-args --params-file FILE -p name:=value).",
    )
    parser.add_argument("--print-config", action="store_true",
                        help="declare and print the parameters, then exit (a smoke run)")
    return parser.parse_args(argv)


def _check_params_files(argv: list[str]) -> None:
    """rcl reports a missing or broken --params-file with a traceback-worthy error; say it in one line instead."""
    import yaml

    for flag, path in zip(argv, argv[1:]):
        if flag != "--params-file":
            continue
        try:
            with open(path, encoding="utf-8") as f:
                yaml.safe_load(f)
        except OSError as e:
            raise UserError(f"cannot read parameter file {path}: {e.strerror}") from None
        except yaml.YAMLError as e:
            raise UserError(f"parameter file {path} is not valid YAML: {str(e).splitlines()[0]}") from None


def main(argv: list[str] | None = None) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor

    argv = sys.argv if argv is None else argv
    try:
        _check_params_files(argv)
        args = _parse_cli(rclpy.utilities.remove_ros_args(argv)[1:])
        rclpy.init(args=argv)
    except UserError as e:
        print(f"recalibrator: error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:  # rcl's RCLInvalidROSArgsError and kin: malformed --ros-args
        print(f"recalibrator: error: {str(e).splitlines()[0]}", file=sys.stderr)
        return 2
    node = None
    code = 0
    try:
        node = RecalibratorNode(NODE_NAME)
        for name, value in node.params.items():
            node.get_logger().info(f"{name}: {value!r}")
        if not args.print_config:
            node.start()
            # Two threads: services wait for a running round to end without blocking the image callbacks.
            executor = MultiThreadedExecutor(num_threads=2)
            executor.add_node(node)
            executor.spin()
    except UserError as e:
        print(f"recalibrator: error: {e}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.stop()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())

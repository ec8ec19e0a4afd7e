"""`recalibrator`: the ROS 2 node. It only wires ROS to the session layer (`selfcal_ros.session`): publishers,
subscriptions, services, parameters and timers. The calibration logic is `core.calibrator.OnlineCalibrator` (the same
engine `selfcal replay` runs); the running service around it (frame queue, threads and their supervisor,
persistence, counters, the /diagnostics values) is `session.CalibrationSession`, which a researcher can drive
without rclpy.

Threads: the executor runs the callbacks (image callbacks only enqueue), the session's ingest thread decodes queued
frames and feeds the calibrator, its worker thread runs fine-tuning rounds; a watchdog timer on the executor restarts
either if it dies and measures the executor's lag. RELIABILITY.md has the fault policy.
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from sensor_msgs.srv import SetCameraInfo
from std_srvs.srv import Trigger

from selfcal_ros.data.bags import COMPRESSED_TOPIC, IMAGE_TOPIC, INFO_TOPIC, decode_compressed, decode_image
from selfcal_ros.errors import UserError
from selfcal_ros.params_file import check_params_files
from selfcal_ros.ros_qos import AdaptiveSubscription
from selfcal_ros.session import CalibrationSession
from selfcal_ros.session.diagnostics import session_status
from selfcal_ros.session.supervisor import WATCHDOG_PERIOD_S

NODE_NAME = "recalibrator"
CALIBRATED_TOPIC = "/camera/camera_info_calibrated"
QOS_CHECK_PERIOD_S = 0.25    # image_reliability auto: how often the publishers' offered QoS is looked at (the frames
#                              before the switch come best effort: at 1 s, 30 of 600 at 30 Hz were lost)


class RecalibratorNode(Node):
    """Parameters are declared in __init__ (so --print-config needs no model); start() loads the model, resumes a
    persisted calibration and starts the subscriptions, services and threads."""

    def __init__(self, name: str = NODE_NAME, **node_kwargs: Any) -> None:
        super().__init__(name, **node_kwargs)
        from selfcal_ros.ros_params import declare_all, make_set_callback, unknown_overrides

        self.params: dict[str, Any] = declare_all(self)
        self.session = CalibrationSession(self.params, self._emit, self._log)
        self.add_on_set_parameters_callback(make_set_callback(self.session.on_params))
        self.image_subs: list[AdaptiveSubscription] = []
        for n in unknown_overrides(self):
            self.session.log("warning", f"unknown parameter '{n}' ignored (known: see --print-config)")

    def start(self, threads: bool = True) -> None:
        """threads=False: no ingest / worker threads (tests drive `session.ingest_pending()` and
        `session.worker_step()`)."""
        s = self.session
        s.open()
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pub_info = self.create_publisher(CameraInfo, CALIBRATED_TOPIC, latched)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        g = self._guard
        mode = self.params["image_reliability"]
        self.image_subs = [AdaptiveSubscription(self, Image, IMAGE_TOPIC, g(self._on_image), mode),
                           AdaptiveSubscription(self, CompressedImage, COMPRESSED_TOPIC, g(self._on_compressed), mode)]
        if mode == "auto":
            self.create_timer(QOS_CHECK_PERIOD_S, g(self._follow_publishers_qos))
        # camera_info drivers publish with either QoS; best effort receives from both.
        self.create_subscription(CameraInfo, INFO_TOPIC, g(self._on_info), qos_profile_sensor_data)
        services = MutuallyExclusiveCallbackGroup()
        self.create_service(Trigger, "~/reset", g(self._srv_reset), callback_group=services)
        self.create_service(Trigger, "~/save", g(self._srv_save), callback_group=services)
        self.create_service(SetCameraInfo, "set_camera_info", g(self._srv_set_camera_info), callback_group=services)
        self.create_timer(self.params["diagnostics_period_s"], g(self._publish_diagnostics))
        s.announce()
        if threads:
            s.start_threads()
            self.create_timer(WATCHDOG_PERIOD_S, g(s.supervisor.watchdog))
        self.get_logger().info(f"calibration file {s.calib_file}")

    def stop(self) -> None:
        self.session.stop()

    def _guard(self, fn):
        """An exception escaping a callback would end executor.spin() and with it the node: log it instead.
        A service answers with its (unfilled, success=False) response."""
        def callback(*args):
            try:
                return fn(*args)
            except Exception as e:  # noqa: BLE001 - a bug in one callback must not stop the node
                self.session.callback_errors += 1
                self.session.log.throttled("error", f"{fn.__name__} failed: {type(e).__name__}: {e}")
                return args[-1] if len(args) == 2 else None
        return callback

    def _log(self, level: str, text: str) -> None:
        logger = self.get_logger()
        # One call site per severity: rclpy refuses a second severity from the same line.
        if level == "error":
            logger.error(text)
        elif level == "warning":
            logger.warning(text)
        elif level == "debug":
            logger.debug(text)
        else:
            logger.info(text)

    # -- callbacks (executor threads; no calibration work here) ----------------------------------------------
    def _on_image(self, msg: Image) -> None:
        self.session.enqueue(msg, decode_image)

    def _on_compressed(self, msg: CompressedImage) -> None:
        self.session.enqueue(msg, decode_compressed)

    def _on_info(self, msg: CameraInfo) -> None:
        from selfcal_ros.ros_convert import camera_info_to_dict

        self.session.on_camera_info(camera_info_to_dict(msg))

    def _follow_publishers_qos(self) -> None:
        for sub in self.image_subs:
            line = sub.update()
            if line:
                self.session.log("info", line)

    def _emit(self, info: dict, stamp: float | None, frame_id: str) -> None:
        from selfcal_ros.ros_convert import dict_to_camera_info, sec_to_stamp

        t = sec_to_stamp(stamp) if stamp is not None else self.get_clock().now().to_msg()
        self.pub_info.publish(dict_to_camera_info(info, t, frame_id))

    def diagnostics_values(self) -> tuple[int, str, dict[str, str]]:
        """-> (level, message, key/values) of the /diagnostics status (levels: session.diagnostics)."""
        level, message, values = session_status(self.session)
        values["image_qos"] = self.image_subs[0].reliability if self.image_subs else ""
        return level, message, values

    def _publish_diagnostics(self) -> None:
        level, message, values = self.diagnostics_values()
        status = DiagnosticStatus(level=bytes([level]), name=f"{self.get_name()}: calibration", message=message,
                                  hardware_id=self.session.frame_id,
                                  values=[KeyValue(key=k, value=v) for k, v in values.items()])
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(arr)

    # -- services --------------------------------------------------------------------------------------------
    def _srv_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success, response.message = self.session.reset()
        return response

    def _srv_save(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success, response.message = self.session.save()
        return response

    def _srv_set_camera_info(self, request: SetCameraInfo.Request,
                             response: SetCameraInfo.Response) -> SetCameraInfo.Response:
        from selfcal_ros.ros_convert import camera_info_to_dict

        response.success, response.status_message = self.session.set_reference(camera_info_to_dict(request.camera_info))
        return response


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


class _CtrlCDeferred:
    """The SIGINT handler while ROS, the node and its executor are set up: it only notes a Ctrl-C, and `release()`
    then installs rclpy's handlers and raises it. Why: the node publishes a resumed K before its executor exists,
    and a Ctrl-C then shut the context down under MultiThreadedExecutor.__init__ (rclpy's handler) or raised inside
    it, leaving it half-built (its __del__ prints a traceback at exit). rclpy.init installs no handler
    (`_init_ros`); rclpy's, installed at release, chain to this one, which from then on raises as Python's default
    handler does. A signal mask cannot do this: threads started at import would still take the signal."""

    def __init__(self) -> None:
        self.setting_up = True
        self.pending = False
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, self)

    def __call__(self, signum: int, frame: object) -> None:
        if self.setting_up:
            self.pending = True
            return
        raise KeyboardInterrupt

    def release(self) -> None:
        from rclpy.signals import SignalHandlerOptions, install_signal_handlers

        install_signal_handlers(SignalHandlerOptions.ALL)
        self.setting_up = False
        if self.pending:
            raise KeyboardInterrupt


def _init_ros(argv: list[str]) -> argparse.Namespace:
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    check_params_files(argv)
    args = _parse_cli(rclpy.utilities.remove_ros_args(argv)[1:])
    try:
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)  # installed later: _CtrlCDeferred
    except RuntimeError as e:  # rcl's RCLInvalidROSArgsError and kin: malformed --ros-args
        raise UserError(str(e).splitlines()[0]) from None
    return args


def main(argv: list[str] | None = None) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor

    argv = sys.argv if argv is None else argv
    node = executor = None
    code = 0
    ctrl_c = _CtrlCDeferred()
    try:
        args = _init_ros(argv)
        node = RecalibratorNode(NODE_NAME)
        for name, value in node.params.items():
            node.get_logger().info(f"{name}: {value!r}")
        if not args.print_config:
            node.start()
            # Two threads: services wait for a running round to end without blocking the image callbacks.
            executor = MultiThreadedExecutor(num_threads=2)
            executor.add_node(node)
        ctrl_c.release()
        if executor is not None:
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

"""`recalibrator`: the ROS 2 node. A thin adapter: messages <-> core, parameters, services, diagnostics.

All calibration logic lives in `selfcal_ros.core.calibrator.OnlineCalibrator` (the same engine `selfcal replay`
runs). Threads: the executor runs the callbacks (image callbacks only enqueue), an ingest thread decodes queued
frames and feeds them to the calibrator (keyframe selection), a worker thread runs fine-tuning rounds. A watchdog
timer restarts either thread if it dies (backoff 0.5 s doubling to 30 s) and measures executor lag.

Fault policy (RELIABILITY.md has the table): whatever happens, the last good calibration stays published (latched)
and on disk; bad input is logged in one throttled line and counted in /diagnostics; a thread fault is ERROR on
/diagnostics until the restarted thread works again.

Test hook: SELFCAL_FAILPOINTS="worker_round:N,ingest:N" makes the next N worker rounds / ingested frames raise
(N = * for always), to exercise the fault path in a live process.
"""
from __future__ import annotations

import argparse
import os
import re
import sys
import threading
import time
import traceback
from collections import OrderedDict, deque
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

from selfcal_ros.core.gate import HoldReason
from selfcal_ros.core.keyframes import frame_problem
from selfcal_ros.errors import UserError
from selfcal_ros.ros_qos import AdaptiveSubscription
from selfcal_ros.session import CalibrationStore, FrameQueue, Resumed, default_calibration_file, parse_failpoints

NODE_NAME = "recalibrator"
IMAGE_TOPIC = "/camera/image_raw"
COMPRESSED_TOPIC = "/camera/image_raw/compressed"
INFO_TOPIC = "/camera/camera_info"
CALIBRATED_TOPIC = "/camera/camera_info_calibrated"
THREADS = ("ingest", "worker")
WATCHDOG_PERIOD_S = 0.5
QOS_CHECK_PERIOD_S = 0.25    # image_reliability auto: how often the publishers' offered QoS is looked at (the frames
#                              before the switch come best effort: at 1 s, 30 of 600 at 30 Hz were lost)
BACKOFF_MAX_S = 30.0
PAUSE_FOR_IMAGES_S = 0.25      # the longest the solver waits between iterations for the image queue to drain
LOG_REPEAT_S = 60.0          # a repeated warning is logged again at most this often, with a count
STATIONARY_S = 10.0          # stream seconds without a keyframe before diagnostics says "no motion"
LENS_DIAGNOSTICS = ("lens_shift_px", "lens_spread_px", "sigma_k1_px")   # refine_distortion: rim px


class RecalibratorNode(Node):
    """Parameters are declared in __init__ (so --print-config needs no model); start() loads the model, resumes a
    persisted calibration and starts the subscriptions, services and threads."""

    def __init__(self, name: str = NODE_NAME, **node_kwargs: Any) -> None:
        super().__init__(name, **node_kwargs)
        from selfcal_ros.ros_params import declare_all, make_set_callback, unknown_overrides

        self.params: dict[str, Any] = declare_all(self)
        self.add_on_set_parameters_callback(make_set_callback(self._on_params))
        self.calibrator = None
        self.nominal = None            # PinholeCamera (FisheyeCamera for a fisheye camera_model) from /camera/camera_info (or the resumed file)
        self.nominal_info: dict | None = None
        self.start_camera = None       # resumed / externally set calibration, used when the calibrator is built
        self.published = None          # PinholeCamera (or FisheyeCamera) last published
        self.fit_rms_px: float | None = None          # fisheye: residual of the published equidistant fit
        self.nominal_fit_rms_px: float | None = None  # fisheye: residual of the nominal's equidistant -> model fit
        self._info_cache: tuple[Any, Any] | None = None   # (camera_info key, camera): one fit per distinct nominal
        self.state, self.reason, self.confidence, self.last_loss = "waiting for camera_info", "", 0.0, float("nan")
        self.code: HoldReason | None = None   # the last round's decision, machine-readable
        self.lens_values: dict[str, float] = {}
        self.learned_values: dict[str, str] = {}     # the learned path's K and 1-sigma after the last round
        self.accepted = 0
        self.frame_id, self.last_stamp = "", None
        self.keyframe_stamp: float | None = None   # stamp of the newest keyframe (stationary detection)
        self.encoding = ""
        self.latencies: deque[float] = deque(maxlen=2000)   # image-callback seconds (bench + diagnostics)
        self.decode_times: deque[float] = deque(maxlen=2000)  # image decoding on the ingest thread
        self.lags: deque[float] = deque(maxlen=2000)        # watchdog timer lateness: is the executor blocked?
        self.decode_errors = 0         # messages that could not be decoded (encoding, size, corrupt data)
        self.rejected = 0              # decoded frames without texture (black, saturated)
        self.frame_errors = 0          # unexpected exceptions on one frame (a bug: logged as ERROR)
        self.callback_errors = 0       # unexpected exceptions in executor callbacks (a bug: logged as ERROR)
        self.diverged = 0              # rounds rolled back by the calibrator (non-finite loss)
        self.save_errors = 0
        self.save_error: str | None = None   # last persistence problem, cleared by a successful save
        self.model_error: str | None = None  # no usable model: publishing only, no recalibration
        self.received = 0              # image messages that reached the callback
        self.faults: dict[str, str] = {}     # thread -> its last fault, until it works again
        self.restarts = {t: 0 for t in THREADS}
        self._consecutive = {t: 0 for t in THREADS}
        self._died: dict[str, float] = {}
        self._failpoints = parse_failpoints(os.environ.get("SELFCAL_FAILPOINTS", ""))
        self._log_seen: OrderedDict[str, list] = OrderedDict()   # throttled messages: key -> [last time, count]
        self.recent_log: deque[tuple[str, str]] = deque(maxlen=200)   # (level, line): tests and post-mortems
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._threads: dict[str, threading.Thread] = {}
        self._last_tick: float | None = None
        self.queue = FrameQueue(self.params["queue_size"])
        self.image_subs: list[AdaptiveSubscription] = []
        for n in unknown_overrides(self):
            self._log("warning", f"unknown parameter '{n}' ignored (known: see --print-config)")

    # -- set-up ----------------------------------------------------------------------------------------------
    def start(self, threads: bool = True) -> None:
        """threads=False: no ingest / worker threads (tests drive `ingest_pending()` and `worker_step()`)."""
        self.calib_file = Path(self.params["calibration_file"] or default_calibration_file(self.params["camera_name"]))
        self._check_store()
        self._load_model()
        self._resume()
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
        if self.published is not None:
            self._publish(self.published)  # downstream has a calibration from the first moment
        if threads:
            for name in THREADS:
                self._spawn(name)
            self.create_timer(WATCHDOG_PERIOD_S, g(self._watchdog))
        self.get_logger().info(f"calibration file {self.calib_file}")

    def _guard(self, fn):
        """An exception escaping a callback would end executor.spin() and with it the node: log it instead.
        A service answers with its (unfilled, success=False) response."""
        def callback(*args):
            try:
                return fn(*args)
            except Exception as e:  # noqa: BLE001 - a bug in one callback must not stop the node
                self.callback_errors += 1
                self._log_throttled("error", f"{fn.__name__} failed: {type(e).__name__}: {e}")
                return args[-1] if len(args) == 2 else None
        return callback

    def _store(self) -> CalibrationStore:
        return CalibrationStore(self.calib_file, self.params["camera_model"], self.params["camera_name"],
                                bool(self.params.get("refine_distortion")))

    def _check_store(self) -> None:
        """Leftovers of an interrupted save removed; an unwritable file said at start-up, not at the first accept."""
        store = self._store()
        for note in store.clean_stale_temp():
            self._log("warning", note)
        problem = store.write_problem()
        if problem:
            self.save_error = problem
            self._log("error", f"{problem}: calibrations are published but will not persist")

    def _load_model(self) -> None:
        """Load the checkpoint at start-up. Without a usable one the node still serves the persisted / nominal
        K downstream (ERROR on /diagnostics), so a bad model file never leaves perception without a calibration."""
        from selfcal_ros.assets_path import default_model_path
        from selfcal_ros.loading import load_model

        self.loaded = None
        try:
            if not self.params["model_path"] and not default_model_path().is_file():
                raise UserError(f"bundled default model missing ({default_model_path()}); set model_path")
            self.loaded = load_model(self.params)
        except UserError as e:
            self.model_error = f"no recalibration: {e}"
            self._log("error", f"{self.model_error}; publishing the persisted / nominal calibration only")
            return
        self.get_logger().info(f"model {self.loaded.path} on {self.loaded.device}")

    def _resume(self) -> None:
        """A persisted calibration becomes the starting and published K; a corrupt one is set aside."""
        got = self._store().resume()
        if isinstance(got, str):
            self._log("warning", got)
        elif isinstance(got, Resumed):
            self.start_camera = self.published = got.camera
            self.nominal_info = got.lens_info
            self.state = "resumed"
            self.get_logger().info(f"resumed calibration from {self.calib_file}: {_fmt(got.camera)}")

    def stop(self) -> None:
        self._stop.set()
        for t in list(self._threads.values()):
            t.join(timeout=30)

    # -- logging ---------------------------------------------------------------------------------------------
    def _log(self, level: str, text: str) -> None:
        self.recent_log.append((level, text))
        logger = self.get_logger()
        # One call site per severity: rclpy refuses a second severity from the same line.
        if level == "error":
            logger.error(text)
        elif level == "warning":
            logger.warning(text)
        else:
            logger.info(text)

    def _log_throttled(self, level: str, text: str) -> None:
        """Bad input is logged once per kind (numbers ignored), then at most every LOG_REPEAT_S with a count,
        so a broken stream neither floods the log nor grows memory (at most 64 kinds are remembered)."""
        key = re.sub(r"[-+]?\d[\d.e+-]*", "#", text)
        now = time.monotonic()
        with self._lock:
            seen = self._log_seen.get(key)
            if seen is not None and now - seen[0] < LOG_REPEAT_S:
                seen[1] += 1
                return
            repeats = seen[1] if seen else 0
            self._log_seen[key] = [now, 0]
            self._log_seen.move_to_end(key)
            while len(self._log_seen) > 64:
                self._log_seen.popitem(last=False)
        self._log(level, text + (f" (and {repeats} similar since)" if repeats else ""))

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
        from selfcal_ros.ros_convert import camera_info_to_dict

        info = camera_info_to_dict(msg)
        try:
            cam = self._camera_from_info(info, cache=True)
        except UserError as e:
            self._log_throttled("warning", f"ignoring nominal camera_info: {e}")
            return
        with self._lock:
            # the raw D, not a parsed lens: this runs for every frame's camera_info (_camera_from_info checked it)
            same_lens = _lens_key(self.nominal_info) == _lens_key(info)
            if self.nominal == cam and same_lens:
                return
            first = self.nominal is None
            self.nominal, self.nominal_info = cam, info
            if self.calibrator is not None:
                if not same_lens:
                    self.calibrator.set_distortion(self._lens(info))
                self.calibrator.set_nominal(cam)
                self.get_logger().info(f"nominal camera_info changed: {_fmt(cam)} (bounds follow it)")
                return
            if self.published is None:
                self.published = cam
                self.state = "nominal"
        if first:
            self.get_logger().info(f"nominal camera_info: {_fmt(cam)}")
            self._publish(self.published)

    def _camera_from_info(self, info: dict, cache: bool = False):
        """CameraInfo plain data -> the camera the calibrator learns: K as a PinholeCamera, or for a fisheye
        camera_model the model fitted to the `equidistant` camera_info (UserError for another distortion model).
        cache: the nominal arrives with every frame, the fit costs ~0.1-1 s: refit only when the message changes."""
        from selfcal_ros.core.camera import PinholeCamera
        from selfcal_ros.core.fisheye_camera import EQUIDISTANT, camera_from_info

        model = self.params["camera_model"]
        if model == "pinhole":
            if info.get("distortion_model") == EQUIDISTANT:
                raise UserError(f"camera_info is {EQUIDISTANT} (a fisheye) but camera_model is pinhole; set "
                                "camera_model ucm, eucm or ds")
            self._lens(info)               # a D the pinhole path cannot hold is refused here, in one line
            return PinholeCamera.from_camera_info(info)
        key = (info.get("width"), info.get("height"), info.get("distortion_model"), tuple(info.get("k") or ()),
               tuple(info.get("d") or ()))
        hit = self._info_cache
        if cache and hit is not None and hit[0] == key:
            return hit[1]
        cam = camera_from_info(info, model)
        if cache:
            self._info_cache = (key, cam)
            self.nominal_fit_rms_px = cam.fit_rms_px
        return cam

    def _on_params(self, updates: dict[str, Any]) -> None:
        self.params.update(updates)
        if self.calibrator is not None:
            self.calibrator.set_option(**updates)
        if "queue_size" in updates:
            self.queue.size = updates["queue_size"]
        if "calibration_file" in updates and hasattr(self, "calib_file"):
            self.calib_file = Path(updates["calibration_file"] or default_calibration_file(self.params["camera_name"]))

    # -- threads ---------------------------------------------------------------------------------------------
    def _failpoint(self, name: str) -> None:
        n = self._failpoints.get(name, 0)
        if n:
            self._failpoints[name] = n - 1 if n > 0 else n
            raise RuntimeError(f"failpoint {name}")

    def _spawn(self, name: str) -> None:
        loop = {"ingest": self._ingest_loop, "worker": self._worker_loop}[name]
        t = threading.Thread(target=self._thread_main, args=(name, loop), name=f"selfcal-{name}", daemon=True)
        self._threads[name] = t
        t.start()

    def _thread_main(self, name: str, loop) -> None:
        try:
            loop()
        except Exception as e:  # noqa: BLE001 - any fault: the watchdog restarts this thread
            self._on_fault(name, e)

    def _on_fault(self, name: str, e: BaseException) -> None:
        text = f"{name} thread failed: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
        with self._lock:
            self.faults[name] = text
            self._died[name] = time.monotonic()
            self._consecutive[name] += 1
        self._log("error", f"{text}; the last good calibration stays published, restarting the thread")
        self.get_logger().debug("".join(traceback.format_exception(e)))   # for developers, not the operator

    def _recovered(self, name: str) -> None:
        if self._consecutive[name] or name in self.faults:
            with self._lock:
                self._consecutive[name] = 0
                self.faults.pop(name, None)

    def _follow_publishers_qos(self) -> None:
        for sub in self.image_subs:
            line = sub.update()
            if line:
                self._log("info", line)

    def _watchdog(self) -> None:
        """On the executor: measures its own lateness (a blocked executor shows here) and restarts dead threads."""
        now = time.monotonic()
        if self._last_tick is not None:
            self.lags.append(max(0.0, now - self._last_tick - WATCHDOG_PERIOD_S))
        self._last_tick = now
        if self._stop.is_set():
            return
        for name, t in list(self._threads.items()):
            if t.is_alive():
                continue
            with self._lock:
                if name not in self._died:  # died without an Exception (SystemExit, ...): still a fault
                    self.faults[name] = f"{name} thread exited unexpectedly"
                    self._died[name], self._consecutive[name] = now, self._consecutive[name] + 1
                backoff = min(BACKOFF_MAX_S, WATCHDOG_PERIOD_S * 2 ** (self._consecutive[name] - 1))
                if now - self._died[name] < backoff:
                    continue
                del self._died[name]
                self.restarts[name] += 1
            self._log("warning", f"{name} thread restarted (restart {self.restarts[name]})")
            self._spawn(name)

    def _ensure_calibrator(self) -> bool:
        from selfcal_ros.loading import calibrator_from_params

        with self._lock:
            if self.calibrator is not None:
                return True
            nominal, start = self.nominal or self.start_camera, self.start_camera
            if nominal is None or self.loaded is None:
                return False
        # Built outside the lock: it takes ~0.5 s, and executor callbacks (camera_info, services) take the lock.
        cal = calibrator_from_params(self.params, nominal, start, self.loaded, distortion=self._lens())
        cal.window.pause = lambda: self.queue.wait_idle(PAUSE_FOR_IMAGES_S)   # images first, then the solve
        with self._lock:
            if self.nominal is not None and self.nominal != nominal:
                cal.set_nominal(self.nominal)   # a new nominal arrived meanwhile
            if self.start_camera is not start:  # set_camera_info or ~/reset meanwhile
                cal.set_reference(self.start_camera) if self.start_camera else cal.reset(self.nominal or nominal)
            self.calibrator = cal
            self.state = "collecting"
        return True

    def _ingest_loop(self) -> None:
        while not self._stop.is_set():
            item = self.queue.get(timeout=0.2)
            if item is not None:
                try:
                    self.ingest(item)
                finally:
                    self.queue.done()

    def ingest_pending(self) -> int:
        """Process every queued frame now, on the caller's thread (tests); returns how many."""
        n = 0
        while (item := self.queue.get(timeout=0.0)) is not None:
            try:
                self.ingest(item)
            finally:
                self.queue.done()
            n += 1
        return n

    def ingest(self, item: tuple[Any, Any]) -> None:
        """One queued message: decode, check, hand to the calibrator. Bad input costs one throttled line."""
        from selfcal_ros.ros_convert import stamp_to_sec

        self._failpoint("ingest")
        msg, decode = item
        try:
            t0 = time.perf_counter()
            image = decode(msg)
            self.decode_times.append(time.perf_counter() - t0)
        except UserError as e:
            self.decode_errors += 1
            self._log_throttled("warning", f"dropping image: {e}")
            return
        encoding = str(getattr(msg, "encoding", None) or getattr(msg, "format", ""))
        if self.encoding and encoding != self.encoding:
            self._log_throttled("info", f"image encoding changed {self.encoding} -> {encoding}")
        self.encoding = encoding
        problem = frame_problem(image)
        if problem:
            self.rejected += 1
            self._log_throttled("warning", f"frame skipped: {problem}")
            return
        stamp, frame_id = stamp_to_sec(msg.header.stamp), str(msg.header.frame_id)
        try:
            if not self._ensure_calibrator():
                if self.loaded is not None:
                    self._log_throttled("warning", f"waiting for {INFO_TOPIC} (no nominal calibration yet): "
                                                   "images are skipped")
                return
            before = self.calibrator.image_size
            if self.calibrator.add_frame(stamp, image, content_checked=True):
                self.keyframe_stamp = stamp
            self.frame_id, self.last_stamp = frame_id, stamp
        except UserError as e:
            self._log_throttled("warning", f"frame skipped: {e}")
            return
        except Exception as e:  # noqa: BLE001 - the node stays alive whatever one frame does
            self.frame_errors += 1
            self._log_throttled("error", f"frame skipped: {type(e).__name__}: {e}")
            return
        self._recovered("ingest")
        for note in self.calibrator.pop_events():
            self._log_throttled("warning", note)
        size = self.calibrator.image_size
        if before != size:
            self._check_aspect(size)
            if self.calibrator.published != self.published:
                self._publish(self.calibrator.published)  # K at the new image resolution

    def _check_aspect(self, size: tuple[int, int]) -> None:
        """Images with another aspect ratio than the nominal's are probably another camera mode (a crop, not a
        scale): K is still scaled per axis, but say so."""
        ref = self.nominal or self.start_camera
        if ref is not None and abs((size[0] / size[1]) / (ref.width / ref.height) - 1.0) > 0.02:
            self._log_throttled("warning", f"images {size[0]}x{size[1]} have another aspect ratio than the nominal "
                                           f"{ref.width}x{ref.height}: K scaled per axis, check the camera mode")

    def _worker_loop(self) -> None:
        idle = 0
        while not self._stop.is_set():
            ran, idle = self.worker_step(idle)
            if not ran:
                self._stop.wait(0.1)

    def worker_step(self, idle: int = 0) -> tuple[bool, int]:
        """One fine-tuning round if one is due -> (ran?, idle rounds so far). Exceptions propagate: the thread
        dies and the watchdog restarts it (the published K is only ever replaced by an accepted estimate)."""
        cal = self.calibrator
        if cal is None or not cal.ready() or (cal.keyframes_since_round == 0 and idle >= self.params["idle_rounds"]):
            return False, idle
        idle = 0 if cal.keyframes_since_round > 0 else idle + 1
        self._failpoint("worker_round")
        est = cal.run_round()
        self._on_estimate(est)
        self._recovered("worker")
        return True, idle

    def _on_estimate(self, est) -> None:
        with self._lock:
            self.reason, self.confidence, self.last_loss = est.reason, est.confidence, est.loss
            self.code = est.decision.code
            self.state = "calibrated" if self.accepted or est.accepted else "calibrating"
            if self.code is HoldReason.DIVERGED:
                self.diverged += 1
            # a refined lens' stability, px at the image rim (its shift against the published lens, its spread
            # over the stable rounds, its 1-sigma)
            self.lens_values = {k: v for k, v in est.excitation.items() if k in LENS_DIAGNOSTICS}
            if est.learned is not None:
                self.learned_values = {**{f"learned_{k}": f"{v:.3f}" for k, v in
                                          est.learned.camera.pinhole.as_dict().items()},
                                       "learned_sigma_fx_pct": f"{100 * est.learned.sigma_rel:.3f}",
                                       "learned_settled": str(est.learned.settled)}
        if est.accepted:
            self.accepted += 1
            self.get_logger().info(f"round {est.round}: {est.reason}; K {_fmt(est.published)}")
            self._publish(est.published, est.stamp)
            self._persist(est.published)
        elif self.code is HoldReason.DIVERGED:
            self._log_throttled("warning", f"round {est.round}: {est.reason}")
        else:
            self.get_logger().debug(f"round {est.round}: {est.reason}")

    # -- output ----------------------------------------------------------------------------------------------
    def _lens(self, info: dict | None = None):
        """The LensDistortion of `info` (default: the nominal's), None for none or a fisheye camera_model.
        UserError (one line) for a lens the configured estimator cannot hold."""
        from selfcal_ros.core.calibrator import check_distortion
        from selfcal_ros.core.distortion import LensDistortion

        info = self.nominal_info if info is None else info
        if not info or self.params["camera_model"] != "pinhole":
            return None
        lens = LensDistortion.from_camera_info(info)
        check_distortion(lens, str(self.params.get("estimator", "auto")), bool(self.params.get("refine_distortion")))
        return lens

    def _distortion(self, cam=None) -> tuple[list[float], str]:
        """The D published with `cam`: its own lens when refined (refine_distortion), else the nominal's."""
        lens = getattr(cam, "lens", None)
        if lens is not None:
            return list(lens.coeffs), lens.model
        info = self.nominal_info or {}
        return list(info.get("d") or [0.0] * 5), str(info.get("distortion_model") or "plumb_bob")

    def _publish(self, cam, stamp: float | None = None) -> None:
        """CameraInfo at the incoming image resolution; header of the newest image used (now before any image)."""
        from selfcal_ros.ros_convert import dict_to_camera_info, sec_to_stamp

        cal = self.calibrator
        if cal is not None and cal.image_size is not None and (cam.width, cam.height) != cal.image_size:
            cam = cam.scaled(*cal.image_size)
        t = stamp if stamp is not None else self.last_stamp
        if hasattr(cam, "camera_info_and_residual"):   # a fisheye: equidistant K, D fitted over its field of view
            info, self.fit_rms_px = cam.camera_info_and_residual(self.frame_id)
        else:
            d, model = self._distortion(cam)
            info = cam.to_camera_info(d, model)
        msg = dict_to_camera_info(info, sec_to_stamp(t) if t is not None else
                                  self.get_clock().now().to_msg(), self.frame_id)
        with self._lock:
            self.published = cam
        self.pub_info.publish(msg)

    def _persist(self, cam) -> bool:
        """Atomic write (session.CalibrationStore.save): a crash or power cut leaves the old or the new file."""
        error = self._store().save(cam, *self._distortion(cam))
        if error:
            self.save_errors += 1
            self.save_error = error
            self._log_throttled("error", error)
            return False
        self.save_error = None
        return True

    def diagnostics_values(self) -> tuple[int, str, dict[str, str]]:
        """-> (level, message, key/values) of the /diagnostics status."""
        cal = self.calibrator

        def ms(xs) -> np.ndarray:
            return np.array(xs.copy()) * 1e3 if xs else np.array([float("nan")])  # copy: atomic, others append

        lat, dec, lag = ms(self.latencies), ms(self.decode_times), ms(self.lags)
        with self._lock:
            faults = list(self.faults.values())   # a snapshot: threads change it
        still = (self.last_stamp - self.keyframe_stamp) if self.last_stamp is not None and \
            self.keyframe_stamp is not None else 0.0
        values = {"state": self.state, "confidence": f"{self.confidence:.3f}", "reason": self.reason,
                  "hold_reason": self.code.value if self.code is not None else "",
                  "rounds": str(cal.rounds if cal else 0), "steps": str(cal.steps if cal else 0),
                  "loss": f"{self.last_loss:.5f}", "accepted": str(self.accepted),
                  "received": str(self.received), "frames": str(cal.frames_seen if cal else 0),
                  "keyframes": str(cal.keyframes if cal else 0),
                  "dropped": str(self.queue.dropped), "queue": str(len(self.queue)), "queue_peak": str(self.queue.peak),
                  "queue_size": str(self.queue.size), "buffer": str(len(cal.buffer) if cal else 0),
                  "decode_errors": str(self.decode_errors), "rejected_frames": str(self.rejected),
                  "frame_errors": str(self.frame_errors), "diverged": str(self.diverged),
                  "save_errors": str(self.save_errors), "seconds_since_keyframe": f"{still:.1f}",
                  "worker_restarts": str(self.restarts["worker"]), "ingest_restarts": str(self.restarts["ingest"]),
                  "fault": "; ".join(faults), "callback_errors": str(self.callback_errors),
                  "callback_ms_median": f"{np.median(lat):.3f}", "callback_ms_p99": f"{np.percentile(lat, 99):.3f}",
                  "callback_ms_max": f"{np.max(lat):.3f}",
                  "decode_ms_median": f"{np.median(dec):.3f}", "decode_ms_p99": f"{np.percentile(dec, 99):.3f}",
                  "executor_lag_ms_p99": f"{np.percentile(lag, 99):.3f}", "executor_lag_ms_max": f"{np.max(lag):.3f}",
                  "image_qos": self.image_subs[0].reliability if self.image_subs else ""}
        if self.published is not None:    # fx .. cy in px; a fisheye's shape or a lens' k1, k2 with more digits
            values.update({k: f"{v:.3f}" if i < 4 else f"{v:.6f}"
                           for i, (k, v) in enumerate(self.published.as_dict().items())})
        values.update({k: f"{v:.3f}" for k, v in self.lens_values.items()})
        values.update(self.learned_values)
        values["net_steps"] = str(cal.net_steps if cal else 0)
        values["camera_model"] = self.params["camera_model"]
        if self.params["camera_model"] != "pinhole":
            # The native parameters above (fx .. and the shape), the published form, and how well the published
            # form reproduces them.
            values["distortion_model"] = "equidistant"
            values["equidistant_fit_rms_px"] = "" if self.fit_rms_px is None else f"{self.fit_rms_px:.4f}"
            values["nominal_fit_rms_px"] = "" if self.nominal_fit_rms_px is None else f"{self.nominal_fit_rms_px:.4f}"
        message = self.reason or self.state
        if faults or self.model_error:
            level, message = DiagnosticStatus.ERROR, "; ".join([*faults, self.model_error or ""]).strip("; ")
        elif self.published is None or self.save_error or self.code in (HoldReason.DIVERGED, HoldReason.DISAGREEMENT):
            level = DiagnosticStatus.WARN
            message = self.save_error or message
        else:
            level = DiagnosticStatus.OK
        if cal is not None and still > STATIONARY_S and level == DiagnosticStatus.OK:
            message = f"no motion for {still:.0f} s: holding the published K ({message})"
        return level, message, values

    def _publish_diagnostics(self) -> None:
        level, message, values = self.diagnostics_values()
        status = DiagnosticStatus(level=level, name=f"{self.get_name()}: calibration", hardware_id=self.frame_id,
                                  message=message, values=[KeyValue(key=k, value=v) for k, v in values.items()])
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(arr)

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
        try:
            self.calib_file.unlink(missing_ok=True)  # a restart must not resume what was just reset
        except OSError as e:
            self._log("error", f"cannot remove {self.calib_file} ({e.strerror}): a restart would resume it")
        response.success, response.message = True, f"reset to the nominal K {_fmt(nominal)}"
        return response

    def _srv_save(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        cam = self.published
        if cam is None:
            response.success, response.message = False, "no calibration to save yet"
        else:
            response.success = self._persist(cam)
            response.message = f"saved {_fmt(cam)} to {self.calib_file}" if response.success else \
                f"save failed: {self.save_error}"
        return response

    def _srv_set_camera_info(self, request: SetCameraInfo.Request,
                             response: SetCameraInfo.Response) -> SetCameraInfo.Response:
        from selfcal_ros.ros_convert import camera_info_to_dict

        info = camera_info_to_dict(request.camera_info)
        try:
            cam = self._camera_from_info(info)
        except UserError as e:
            response.success, response.status_message = False, f"refused: {e}"
            return response
        with self._lock:
            self.nominal_info = info
            if self.calibrator is not None:
                self.calibrator.set_distortion(self._lens(info))   # checked by _camera_from_info above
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


def _lens_key(info: dict | None) -> tuple:
    """A CameraInfo's distortion as plain data, for comparing two of them without parsing."""
    info = info or {}
    return str(info.get("distortion_model") or "plumb_bob"), tuple(info.get("d") or ())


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
                doc = yaml.safe_load(f)
        except OSError as e:
            raise UserError(f"cannot read parameter file {path}: {e.strerror}") from None
        except (yaml.YAMLError, UnicodeDecodeError) as e:
            raise UserError(f"parameter file {path} is not valid YAML: {str(e).splitlines()[0]}") from None
        _check_params_layout(doc, path)


def _check_params_layout(doc: Any, path: str) -> None:
    """`node: {ros__parameters: {...}}` (namespaces may nest); rcl's own message for a wrong layout names C files."""
    if doc is None:
        return
    if not isinstance(doc, dict):
        raise UserError(f"parameter file {path}: expected a mapping of node names, got a {type(doc).__name__}")
    for key, value in doc.items():
        if key == "ros__parameters":
            if not isinstance(value, dict):
                raise UserError(f"parameter file {path}: 'ros__parameters' must be a mapping of names to values")
        elif isinstance(value, dict):
            _check_params_layout(value, path)
        else:
            raise UserError(f"parameter file {path}: '{key}' must be a node name holding 'ros__parameters'")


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

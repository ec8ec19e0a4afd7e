"""`CalibrationSession`: the running service without ROS. It owns the calibrator, the nominal and published K as
the service sees them, the frame queue, the threads and their supervisor, persistence and the counters behind
/diagnostics. `node.py` only turns messages into plain data and back; a researcher can drive a session with
`enqueue` / `ingest_pending` / `worker_step` and read what it would publish from its `emit` callback.

Fault policy (RELIABILITY.md has the table): whatever happens, the last good calibration stays published (latched)
and on disk; bad input is logged in one throttled line and counted; a thread fault is ERROR on /diagnostics until
the restarted thread works again.
"""
from __future__ import annotations

import os
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable

from selfcal_ros.core.gate import HoldReason
from selfcal_ros.core.keyframes import frame_problem
from selfcal_ros.data.bags import INFO_TOPIC
from selfcal_ros.errors import UserError
from selfcal_ros.session.frames import FrameQueue
from selfcal_ros.session.logbook import Logbook, Sink
from selfcal_ros.session.schedule import RoundSchedule
from selfcal_ros.session.store import CalibrationStore, Resumed, default_calibration_file
from selfcal_ros.session.supervisor import Supervisor

PAUSE_FOR_IMAGES_S = 0.25      # the longest the solver waits between iterations for the image queue to drain
LENS_DIAGNOSTICS = ("lens_shift_px", "lens_spread_px", "sigma_k1_px")   # refine_distortion: rim px

Emit = Callable[[dict, "float | None", str], None]   # (CameraInfo plain data, stamp or None for now, frame_id)


class CalibrationSession:
    """params: the node parameter table's values (shared with the caller: updates go through `on_params`).
    emit: publishes one calibration. log: where log lines go."""

    def __init__(self, params: dict[str, Any], emit: Emit, log: Sink) -> None:
        self.params = params
        self.emit = emit
        self.log = Logbook(log)
        self.calibrator = None
        self.loaded = None
        self.nominal = None            # PinholeCamera (FisheyeCamera for a fisheye camera_model) from camera_info
        self.nominal_info: dict | None = None
        self.start_camera = None       # resumed / externally set calibration, used when the calibrator is built
        self.published = None          # the camera last published
        self.fit_rms_px: float | None = None          # fisheye: residual of the published equidistant fit
        self.nominal_fit_rms_px: float | None = None  # fisheye: residual of the nominal's equidistant -> model fit
        self._info_cache: tuple[Any, Any] | None = None   # (camera_info key, camera): one fit per distinct nominal
        self.state, self.reason, self.confidence, self.last_loss = "waiting for camera_info", "", 0.0, float("nan")
        self.code: HoldReason | None = None   # the last round's decision, machine-readable
        self.lens_values: dict[str, float] = {}
        self.learned_values: dict[str, str] = {}     # the learned path's K and 1-sigma after the last round
        self.accepted = 0
        self.round_started: float | None = None   # time.monotonic() at the start of the running round, else None
        self.frame_id, self.last_stamp = "", None
        self.keyframe_stamp: float | None = None   # stamp of the newest keyframe (stationary detection)
        self.encoding = ""
        self.latencies: deque[float] = deque(maxlen=2000)   # enqueue seconds on the image callback
        self.decode_times: deque[float] = deque(maxlen=2000)  # image decoding on the ingest thread
        self.decode_errors = 0         # messages that could not be decoded (encoding, size, corrupt data)
        self.rejected = 0              # decoded frames without texture (black, saturated)
        self.frame_errors = 0          # unexpected exceptions on one frame (a bug: logged as ERROR)
        self.callback_errors = 0       # unexpected exceptions in the caller's callbacks (a bug)
        self.diverged = 0              # rounds rolled back by the calibrator (non-finite loss)
        self.save_errors = 0
        self.save_error: str | None = None   # last persistence problem, cleared by a successful save
        self.model_error: str | None = None  # no usable model: publishing only, no recalibration
        self.received = 0              # image messages that reached the callback
        self.lock = threading.RLock()
        self.queue = FrameQueue(params["queue_size"])
        self.schedule = RoundSchedule.from_params(params, live=True)
        self.supervisor = Supervisor({"ingest": self._ingest_loop, "worker": self._worker_loop}, self.log,
                                     os.environ.get("SELFCAL_FAILPOINTS", ""))
        self.calib_file = self._calib_path()

    # -- set-up ----------------------------------------------------------------------------------------------
    def _calib_path(self) -> Path:
        return Path(self.params["calibration_file"] or default_calibration_file(self.params["camera_name"]))

    def _store(self) -> CalibrationStore:
        return CalibrationStore(self.calib_file, self.params["camera_model"], self.params["camera_name"],
                                bool(self.params.get("refine_distortion")))

    def open(self) -> None:
        """Check the calibration file, load the model, resume a persisted calibration (call `announce` once the
        caller can publish)."""
        store = self._store()
        for note in store.clean_stale_temp():      # leftovers of an interrupted save
            self.log("warning", note)
        problem = store.write_problem()             # said at start-up, not at the first accept
        if problem:
            self.save_error = problem
            self.log("error", f"{problem}: calibrations are published but will not persist")
        self._load_model()
        got = store.resume()                        # a corrupt file is set aside
        if isinstance(got, str):
            self.log("warning", got)
        elif isinstance(got, Resumed):
            self.start_camera = self.published = got.camera
            self.nominal_info = got.lens_info
            self.state = "resumed"
            self.log("info", f"resumed calibration from {self.calib_file}: {fmt(got.camera)}")

    def _load_model(self) -> None:
        """Without a usable checkpoint the session still serves the persisted / nominal K (ERROR on /diagnostics),
        so a bad model file never leaves perception without a calibration."""
        from selfcal_ros.assets_path import default_model_path
        from selfcal_ros.loading import load_model

        try:
            if not self.params["model_path"] and not default_model_path().is_file():
                raise UserError(f"bundled default model missing ({default_model_path()}); set model_path")
            self.loaded = load_model(self.params)
        except UserError as e:
            self.model_error = f"no recalibration: {e}"
            self.log("error", f"{self.model_error}; publishing the persisted / nominal calibration only")
            return
        self.log("info", f"model {self.loaded.path} on {self.loaded.device}")

    def announce(self) -> None:
        """Downstream has a calibration from the first moment: the resumed one, if any."""
        if self.published is not None:
            self.publish(self.published)

    def start_threads(self) -> None:
        self.supervisor.start()

    def stop(self) -> None:
        self.supervisor.stop()

    def on_params(self, updates: dict[str, Any]) -> None:
        self.params.update(updates)
        if self.calibrator is not None:
            self.calibrator.set_option(**updates)
        if "queue_size" in updates:
            self.queue.size = updates["queue_size"]
        if "idle_rounds" in updates:
            self.schedule.idle_rounds = int(updates["idle_rounds"])
        if "calibration_file" in updates:
            self.calib_file = self._calib_path()

    # -- nominal ---------------------------------------------------------------------------------------------
    def on_camera_info(self, info: dict) -> None:
        """The nominal CameraInfo (it arrives with every frame): a change moves the calibrator's bounds."""
        try:
            cam = self.camera_from_info(info, cache=True)
        except UserError as e:
            self.log.throttled("warning", f"ignoring nominal camera_info: {e}")
            return
        with self.lock:
            # the raw D, not a parsed lens: this runs for every frame's camera_info (camera_from_info checked it)
            same_lens = _lens_key(self.nominal_info) == _lens_key(info)
            if self.nominal == cam and same_lens:
                return
            first = self.nominal is None
            self.nominal, self.nominal_info = cam, info
            if self.calibrator is not None:
                if not same_lens:
                    self.calibrator.set_distortion(self.lens(info))
                self.calibrator.set_nominal(cam)
                self.log("info", f"nominal camera_info changed: {fmt(cam)} (bounds follow it)")
                return
            if self.published is None:
                self.published = cam
                self.state = "nominal"
        if first:
            self.log("info", f"nominal camera_info: {fmt(cam)}")
            self.publish(self.published)

    def camera_from_info(self, info: dict, cache: bool = False):
        """CameraInfo plain data -> the camera the calibrator learns: K as a PinholeCamera, or for a fisheye
        camera_model the model fitted to the `equidistant` camera_info (UserError for another distortion model).
        cache: the nominal arrives with every frame, the fit costs ~0.1-1 s: refit only when the message changes."""
        from selfcal_ros.core.cameras.registry import camera_from_info

        model = self.params["camera_model"]
        if model == "pinhole":
            cam = camera_from_info(info, model)
            self.lens(info)               # a D the pinhole path cannot hold is refused here, in one line
            return cam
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

    def lens(self, info: dict | None = None):
        """The LensDistortion of `info` (default: the nominal's), None for none or a fisheye camera_model.
        UserError (one line) for a lens the configured estimator cannot hold."""
        from selfcal_ros.core.calibrator import check_distortion
        from selfcal_ros.core.cameras.distorted import LensDistortion

        info = self.nominal_info if info is None else info
        if not info or self.params["camera_model"] != "pinhole":
            return None
        lens = LensDistortion.from_camera_info(info)
        check_distortion(lens, str(self.params.get("estimator", "auto")), bool(self.params.get("refine_distortion")))
        return lens

    # -- frames (ingest thread) ------------------------------------------------------------------------------
    def enqueue(self, msg: Any, decode: Callable[[Any], Any]) -> None:
        """Only enqueue (the caller's callback is back for the next message in microseconds): decoding, a BGR swap
        or a JPEG decode of 1242x375 costing milliseconds, happens on the ingest thread."""
        t0 = time.perf_counter()
        self.received += 1
        self.queue.put((msg, decode))
        self.latencies.append(time.perf_counter() - t0)

    def _ingest_loop(self) -> None:
        while not self.supervisor.stopping.is_set():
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

    def ingest(self, item: tuple[Any, Callable[[Any], Any]]) -> None:
        """One queued (message, decoder): decode, check, hand to the calibrator. Bad input costs one throttled
        line. The message needs `header.stamp` (sec, nanosec) and `header.frame_id`."""
        self.supervisor.failpoint("ingest")
        msg, decode = item
        try:
            t0 = time.perf_counter()
            image = decode(msg)
            self.decode_times.append(time.perf_counter() - t0)
        except UserError as e:
            self.decode_errors += 1
            self.log.throttled("warning", f"dropping image: {e}")
            return
        encoding = str(getattr(msg, "encoding", None) or getattr(msg, "format", ""))
        if self.encoding and encoding != self.encoding:
            self.log.throttled("info", f"image encoding changed {self.encoding} -> {encoding}")
        self.encoding = encoding
        problem = frame_problem(image)
        if problem:
            self.rejected += 1
            self.log.throttled("warning", f"frame skipped: {problem}")
            return
        stamp = int(msg.header.stamp.sec) + int(msg.header.stamp.nanosec) * 1e-9
        try:
            if not self._ensure_calibrator():
                if self.loaded is not None:
                    self.log.throttled("warning", f"waiting for {INFO_TOPIC} (no nominal calibration yet): "
                                                  "images are skipped")
                return
            before = self.calibrator.image_size
            if self.calibrator.add_frame(stamp, image, content_checked=True):
                self.keyframe_stamp = stamp
            self.frame_id, self.last_stamp = str(msg.header.frame_id), stamp
        except UserError as e:
            self.log.throttled("warning", f"frame skipped: {e}")
            return
        except Exception as e:  # noqa: BLE001 - the service stays alive whatever one frame does
            self.frame_errors += 1
            self.log.throttled("error", f"frame skipped: {type(e).__name__}: {e}")
            return
        self.supervisor.recovered("ingest")
        for note in self.calibrator.pop_events():
            self.log.throttled("warning", note)
        size = self.calibrator.image_size
        if before != size:
            self._check_aspect(size)
            if self.calibrator.published != self.published:
                self.publish(self.calibrator.published)  # K at the new image resolution

    def _ensure_calibrator(self) -> bool:
        from selfcal_ros.loading import calibrator_from_params

        with self.lock:
            if self.calibrator is not None:
                return True
            nominal, start = self.nominal or self.start_camera, self.start_camera
            if nominal is None or self.loaded is None:
                return False
        # Built outside the lock: it takes ~0.5 s, and the callbacks (camera_info, services) take the lock.
        cal = calibrator_from_params(self.params, nominal, start, self.loaded, distortion=self.lens())
        cal.window.pause = lambda: self.queue.wait_idle(PAUSE_FOR_IMAGES_S)   # images first, then the solve
        with self.lock:
            if self.nominal is not None and self.nominal != nominal:
                cal.set_nominal(self.nominal)   # a new nominal arrived meanwhile
            if self.start_camera is not start:  # set_camera_info or reset meanwhile
                cal.set_reference(self.start_camera) if self.start_camera else cal.reset(self.nominal or nominal)
            self.calibrator = cal
            self.state = "collecting"
        return True

    def _check_aspect(self, size: tuple[int, int]) -> None:
        """Images with another aspect ratio than the nominal's are probably another camera mode (a crop, not a
        scale): K is still scaled per axis, but say so."""
        ref = self.nominal or self.start_camera
        if ref is not None and abs((size[0] / size[1]) / (ref.width / ref.height) - 1.0) > 0.02:
            self.log.throttled("warning", f"images {size[0]}x{size[1]} have another aspect ratio than the nominal "
                                          f"{ref.width}x{ref.height}: K scaled per axis, check the camera mode")

    # -- rounds (worker thread) ------------------------------------------------------------------------------
    def _worker_loop(self) -> None:
        while not self.supervisor.stopping.is_set():
            if not self.worker_step():
                self.supervisor.stopping.wait(0.1)

    def worker_step(self) -> bool:
        """One fine-tuning round if the schedule says one is due -> whether it ran. Exceptions propagate: the
        thread dies and the supervisor restarts it (the published K is only ever replaced by an accepted
        estimate)."""
        cal = self.calibrator
        if not self.schedule.due(cal):
            return False
        self.supervisor.failpoint("worker_round")
        self.round_started = time.monotonic()
        try:
            est = cal.run_round()
        finally:
            self.round_started = None
        self.on_estimate(est)
        self.supervisor.recovered("worker")
        return True

    def on_estimate(self, est) -> None:
        with self.lock:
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
            self.log("info", f"round {est.round}: {est.reason}; K {fmt(est.published)}")
            self.publish(est.published, est.stamp)
            self.persist(est.published)
        elif self.code is HoldReason.DIVERGED:
            self.log.throttled("warning", f"round {est.round}: {est.reason}")
        else:
            self.log("debug", f"round {est.round}: {est.reason}")

    # -- output ----------------------------------------------------------------------------------------------
    def held_distortion(self) -> tuple[list[float], str]:
        """The nominal's D and model: what a pinhole is published and saved with (a camera that carries its own
        lens, refine_distortion's DistortedPinhole, uses that instead: Camera.camera_info_and_residual)."""
        info = self.nominal_info or {}
        return list(info.get("d") or [0.0] * 5), str(info.get("distortion_model") or "plumb_bob")

    def publish(self, cam, stamp: float | None = None) -> None:
        """CameraInfo at the incoming image resolution; stamp of the newest image (None before any image)."""
        cal = self.calibrator
        if cal is not None and cal.image_size is not None and (cam.width, cam.height) != cal.image_size:
            cam = cam.scaled(*cal.image_size)
        # A fisheye publishes equidistant K, D fitted over its field of view (rms); a pinhole its K with the D.
        info, rms = cam.camera_info_and_residual(self.frame_id, *self.held_distortion())
        if rms is not None:
            self.fit_rms_px = rms
        with self.lock:
            self.published = cam
        self.emit(info, stamp if stamp is not None else self.last_stamp, self.frame_id)

    def persist(self, cam) -> bool:
        """Atomic write (CalibrationStore.save): a crash or power cut leaves the old or the new file."""
        error = self._store().save(cam, *self.held_distortion())
        if error:
            self.save_errors += 1
            self.save_error = error
            self.log.throttled("error", error)
            return False
        self.save_error = None
        return True

    # -- requests (the node's services) -> (success, message) -----------------------------------------------
    def reset(self) -> tuple[bool, str]:
        """Back to the nominal K; the calibration file is removed so that a restart does not resume it."""
        with self.lock:
            nominal = self.nominal or self.start_camera
        if nominal is None:
            return False, "no nominal calibration known yet"
        if self.calibrator is not None:
            self.calibrator.reset(nominal)
        self.start_camera = None
        self.accepted, self.state, self.reason, self.confidence = 0, "nominal", "reset to the nominal K", 0.0
        self.publish(nominal)
        try:
            self.calib_file.unlink(missing_ok=True)
        except OSError as e:
            self.log("error", f"cannot remove {self.calib_file} ({e.strerror}): a restart would resume it")
        return True, f"reset to the nominal K {fmt(nominal)}"

    def save(self) -> tuple[bool, str]:
        cam = self.published
        if cam is None:
            return False, "no calibration to save yet"
        if self.persist(cam):
            return True, f"saved {fmt(cam)} to {self.calib_file}"
        return False, f"save failed: {self.save_error}"

    def set_reference(self, info: dict) -> tuple[bool, str]:
        """An external calibration (CameraInfo plain data) becomes the reference and the published K."""
        try:
            cam = self.camera_from_info(info)
        except UserError as e:
            return False, f"refused: {e}"
        with self.lock:
            self.nominal_info = info
            if self.calibrator is not None:
                self.calibrator.set_distortion(self.lens(info))   # checked by camera_from_info above
                self.calibrator.set_reference(cam)
            else:
                self.start_camera = cam
                self.nominal = self.nominal or cam
        self.state, self.reason, self.confidence = "reference", "external calibration set as the reference", 1.0
        self.publish(cam)
        ok = self.persist(cam)
        return ok, f"reference set to {fmt(cam)}" + ("" if ok else " (not persisted)")


def _lens_key(info: dict | None) -> tuple:
    """A CameraInfo's distortion as plain data, for comparing two of them without parsing."""
    info = info or {}
    return str(info.get("distortion_model") or "plumb_bob"), tuple(info.get("d") or ())


def fmt(cam) -> str:
    return f"{cam.width}x{cam.height} fx {cam.fx:.2f} fy {cam.fy:.2f} cx {cam.cx:.2f} cy {cam.cy:.2f}"

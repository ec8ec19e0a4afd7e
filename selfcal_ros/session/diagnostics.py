"""The /diagnostics status of a session as plain data: (level, message, key/values). Levels are
diagnostic_msgs' OK / WARN / ERROR byte values, so the node only wraps them in a message."""
from __future__ import annotations

import time

import numpy as np

from selfcal_ros.core.gate import HoldReason

OK, WARN, ERROR = 0, 1, 2
STATIONARY_S = 10.0          # stream seconds without a keyframe before the status says "no motion"


def _ms(xs) -> np.ndarray:
    return np.array(xs.copy()) * 1e3 if xs else np.array([float("nan")])  # copy: atomic, others append


def session_status(s) -> tuple[int, str, dict[str, str]]:
    """s: a CalibrationSession -> (level, message, values)."""
    cal, sup = s.calibrator, s.supervisor
    lat, dec, lag = _ms(s.latencies), _ms(s.decode_times), _ms(sup.lags)
    faults = sup.fault_lines()
    still = (s.last_stamp - s.keyframe_stamp) if s.last_stamp is not None and s.keyframe_stamp is not None else 0.0
    started = s.round_started    # read once: the worker clears it when the round ends
    running = time.monotonic() - started if started is not None else 0.0
    values = {"state": s.state, "confidence": f"{s.confidence:.3f}", "reason": s.reason,
              "hold_reason": s.code.value if s.code is not None else "",
              "rounds": str(cal.rounds if cal else 0), "round_running_s": f"{running:.1f}",
              "steps": str(cal.steps if cal else 0),
              "loss": f"{s.last_loss:.5f}", "accepted": str(s.accepted),
              "received": str(s.received), "frames": str(cal.frames_seen if cal else 0),
              "keyframes": str(cal.keyframes if cal else 0),
              "dropped": str(s.queue.dropped), "queue": str(len(s.queue)), "queue_peak": str(s.queue.peak),
              "queue_size": str(s.queue.size), "buffer": str(len(cal.buffer) if cal else 0),
              "decode_errors": str(s.decode_errors), "rejected_frames": str(s.rejected),
              "frame_errors": str(s.frame_errors), "diverged": str(s.diverged),
              "save_errors": str(s.save_errors), "seconds_since_keyframe": f"{still:.1f}",
              "worker_restarts": str(sup.restarts["worker"]), "ingest_restarts": str(sup.restarts["ingest"]),
              "fault": "; ".join(faults), "callback_errors": str(s.callback_errors),
              "callback_ms_median": f"{np.median(lat):.3f}", "callback_ms_p99": f"{np.percentile(lat, 99):.3f}",
              "callback_ms_max": f"{np.max(lat):.3f}",
              "decode_ms_median": f"{np.median(dec):.3f}", "decode_ms_p99": f"{np.percentile(dec, 99):.3f}",
              "executor_lag_ms_p99": f"{np.percentile(lag, 99):.3f}", "executor_lag_ms_max": f"{np.max(lag):.3f}"}
    if s.published is not None:    # fx .. cy in px; a fisheye's shape or a lens' k1, k2 with more digits
        values.update({k: f"{v:.3f}" if i < 4 else f"{v:.6f}"
                       for i, (k, v) in enumerate(s.published.as_dict().items())})
    values.update({k: f"{v:.3f}" for k, v in s.lens_values.items()})
    values.update(s.learned_values)
    values["net_steps"] = str(cal.net_steps if cal else 0)
    values["camera_model"] = s.params["camera_model"]
    if s.params["camera_model"] != "pinhole":
        # The native parameters above (fx .. and the shape), the published form, and how well the published
        # form reproduces them.
        values["distortion_model"] = "equidistant"
        values["equidistant_fit_rms_px"] = "" if s.fit_rms_px is None else f"{s.fit_rms_px:.4f}"
        values["nominal_fit_rms_px"] = "" if s.nominal_fit_rms_px is None else f"{s.nominal_fit_rms_px:.4f}"
    message = s.reason or s.state
    if faults or s.model_error:
        level, message = ERROR, "; ".join([*faults, s.model_error or ""]).strip("; ")
    elif s.published is None or s.save_error or s.code in (HoldReason.DIVERGED, HoldReason.DISAGREEMENT):
        level, message = WARN, s.save_error or message
    else:
        level = OK
    if cal is not None and still > STATIONARY_S and level == OK:
        message = f"no motion for {still:.0f} s: holding the published K ({message})"
    return level, message, values

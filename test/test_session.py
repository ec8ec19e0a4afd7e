"""The ROS-free session layer (selfcal_ros/session/): the calibration file, the round schedule and a whole
session driven without rclpy."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from test_node_services import tiny_model  # noqa: E402,F401  (fixture)

from selfcal_ros.core.cameras.pinhole import PinholeCamera  # noqa: E402
from selfcal_ros.core.gate import HoldReason  # noqa: E402
from selfcal_ros.params import defaults  # noqa: E402
from selfcal_ros.session import (CalibrationSession, CalibrationStore, Resumed, RoundSchedule,  # noqa: E402
                                 parse_failpoints)
from selfcal_ros.session.runtime import fmt  # noqa: E402


def test_the_store_saves_resumes_and_sets_a_corrupt_file_aside(tmp_path):
    store = CalibrationStore(tmp_path / "cal" / "cam.yaml", camera_name="cam")
    assert store.resume() is None and store.write_problem() is None       # no file yet; the folder is made
    cam = PinholeCamera(640, 192, 400.0, 401.0, 320.5, 96.25)
    d = [-0.28, 0.07, 0.001, -0.002, 0.0]
    assert store.save(cam, d, "plumb_bob") is None
    got = store.resume()
    assert isinstance(got, Resumed) and got.camera == cam
    assert got.lens_info == {"d": d, "distortion_model": "plumb_bob"}
    store.path.write_text("{{{ not yaml")
    note = store.resume()
    assert isinstance(note, str) and "unusable" in note and "cam.yaml.corrupt" in note
    assert not store.path.exists() and store.path.with_name("cam.yaml.corrupt").read_text() == "{{{ not yaml"


def test_the_store_reports_what_it_cannot_do_as_text(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    store = CalibrationStore(blocker / "cam.yaml")                   # its folder is a file
    assert "not a directory" in store.write_problem()
    assert store.save(PinholeCamera(64, 32, 50.0, 50.0, 32.0, 16.0), [0.0] * 5, "plumb_bob").startswith(
        "cannot save calibration")
    ok = CalibrationStore(tmp_path / "cam.yaml")
    (tmp_path / ".cam.yaml.abc.tmp").write_text("partial")
    assert ok.clean_stale_temp() == ["removed .cam.yaml.abc.tmp, left by a save that was interrupted"]
    assert not list(tmp_path.glob(".cam.yaml.*.tmp"))


def test_parse_failpoints():
    assert parse_failpoints("worker_round:2, ingest:*,x") == {"worker_round": 2, "ingest": -1, "x": -1}


def test_the_session_imports_without_ros():
    code = "import sys, selfcal_ros.session; assert not any(m.split('.')[0] == 'rclpy' for m in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


class _Cal:
    """The two things the schedule reads of a calibrator."""

    def __init__(self, since: int, ready: bool = True) -> None:
        self.keyframes_since_round, self._ready = since, ready

    def ready(self) -> bool:
        return self._ready


def test_one_round_schedule_live_and_replayed():
    live = RoundSchedule(per_round=3, idle_rounds=2, live=True)
    assert not live.due(None) and not live.due(_Cal(5, ready=False))
    assert live.due(_Cal(1))                                   # live: any new keyframe, as fast as it can
    assert [live.due(_Cal(0)) for _ in range(3)] == [True, True, False]   # then idle_rounds on an unchanged buffer
    assert live.due(_Cal(1)) and live.idle == 0                # a new keyframe starts the idle count again
    replayed = RoundSchedule(per_round=3, idle_rounds=2, live=False)
    assert [replayed.due(_Cal(n)) for n in (1, 2, 3, 0)] == [False, False, True, False]   # every 3rd keyframe


def _image_msg(image: np.ndarray, t: float) -> SimpleNamespace:
    """The fields of a sensor_msgs/Image that the session reads (no rclpy here)."""
    stamp = SimpleNamespace(sec=int(t), nanosec=int(round((t - int(t)) * 1e9)))
    return SimpleNamespace(header=SimpleNamespace(stamp=stamp, frame_id="cam"), encoding="rgb8",
                           height=image.shape[0], width=image.shape[1], step=3 * image.shape[1],
                           data=image.tobytes())


def test_a_whole_session_without_ros(tiny_model, tmp_path):  # noqa: F811
    """Camera_info, frames, rounds, the diagnostics values, save and reset: the node's service, driven directly."""
    from selfcal_ros.data.bags import decode_image
    from selfcal_ros.data.synthetic import generate
    from selfcal_ros.session.diagnostics import OK, WARN, session_status

    params = {**defaults(), "model_path": str(tiny_model), "device": "cpu", "net_width": 64, "net_height": 64,
              "calibration_file": str(tmp_path / "cal.yaml"), "queue_size": 1000}
    sent, lines = [], []
    s = CalibrationSession(params, lambda info, stamp, frame_id: sent.append((info, stamp, frame_id)),
                           lambda level, text: lines.append((level, text)))
    s.open()
    s.announce()
    assert s.loaded is not None and sent == [] and session_status(s)[0] == WARN    # nothing to publish yet
    nominal = PinholeCamera(320, 96, 190.0, 188.0, 160.0, 48.0)
    s.on_camera_info(nominal.to_camera_info(d=[0.0] * 5, distortion_model="plumb_bob"))
    assert s.published == nominal and sent[-1][0]["k"][0] == 190.0 and sent[-1][1] is None
    frames = generate("turns", frames=12, seed=0, width=320, height=96).images
    for i, im in enumerate(frames):
        s.enqueue(_image_msg(im, 1.0 + 0.1 * i), decode_image)
    assert s.ingest_pending() == 12 and s.calibrator.frames_seen == 12 and s.frame_id == "cam"
    during = []                             # /diagnostics inside each round (0.2 s into the first)
    run_round = s.calibrator.run_round

    def observed_round():
        time.sleep(0.0 if during else 0.2)
        during.append(float(session_status(s)[2]["round_running_s"]))
        return run_round()

    s.calibrator.run_round = observed_round
    ran = [s.worker_step() for _ in range(3 + params["idle_rounds"])]
    assert ran[0] and not ran[-1] and s.calibrator.rounds == sum(ran)   # the idle rounds end on an unchanged buffer
    assert len(during) == sum(ran) and during[0] >= 0.2
    level, message, values = session_status(s)
    assert values["round_running_s"] == "0.0" and s.round_started is None
    # 12 frames of a random-weight model observe nothing: an OK hold that keeps the nominal, and says why
    assert level == OK and s.code is HoldReason.NOT_OBSERVABLE and message.startswith("hold: not observable")
    assert values["hold_reason"] == "not_observable" and values["rounds"] == str(s.calibrator.rounds) and values["fx"] == "190.000"
    assert s.save() == (True, f"saved {fmt(nominal)} to {tmp_path / 'cal.yaml'}")
    assert (tmp_path / "cal.yaml").is_file()
    ok, text = s.reset()
    assert ok and not (tmp_path / "cal.yaml").exists() and sent[-1][0]["k"][0] == 190.0
    assert s.calibrator.published == s.calibrator.state.reference == nominal
    assert not [t for lv, t in lines if lv == "error"] and s.frame_errors == 0

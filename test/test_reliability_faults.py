"""Reliability, fault rows (RELIABILITY.md): an exception in the worker or ingest thread, a diverging estimate,
SIGKILL / SIGTERM in the middle of a save, and a restart after each.

The thread-fault test runs the node in-process with its executor spinning (so the watchdog timer is real); the
kill-during-save test kills a writer process at each fail point of a save (injected in that process, no race);
the live test does worker faults, SIGKILL and SIGTERM against a real node process."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from conftest import BIN, REPO, wait_for  # noqa: E402
from ros_helper import image_msg, in_process_node, info_msg  # noqa: E402
from test_node_services import HELPER, tiny_model  # noqa: E402,F401  (fixture)
from test_reliability_input import frames  # noqa: E402,F401  (fixture; ros_ctx comes from conftest)

from selfcal_ros.core.cameras.pinhole import PinholeCamera  # noqa: E402

W, H = 320, 96
SAVED = PinholeCamera(W, H, 185.5, 184.0, 158.0, 47.0)
NOMINAL = (W, H, 190.0, 188.0, 160.0, 48.0)
TINY = {"device": "cpu", "net_width": 64, "net_height": 64}


@pytest.fixture
def spinning(ros_ctx):  # noqa: F811
    """Spin nodes added to the returned executor on a background thread (timers and the watchdog run)."""
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor(context=ros_ctx)
    t = threading.Thread(target=ex.spin, daemon=True)
    yield ex, t
    ex.shutdown(timeout_sec=5)


def test_thread_faults_are_error_then_restarted_and_k_kept(ros_ctx, spinning, tiny_model,  # noqa: F811
                                                          frames, tmp_path, monkeypatch):  # noqa: F811
    from selfcal_ros.core.calibrator import OnlineCalibrator

    calls = {"n": 0}
    run_round = OnlineCalibrator.run_round

    def flaky(self):
        calls["n"] += 1
        if calls["n"] <= 2:
            raise RuntimeError("injected fault in round")
        return run_round(self)

    monkeypatch.setattr(OnlineCalibrator, "run_round", flaky)
    monkeypatch.setenv("SELFCAL_FAILPOINTS", "ingest:1")          # the first frame also kills the ingest thread
    calib = tmp_path / "cal.yaml"
    SAVED.save_yaml(calib)
    # min_loss_gain 1: the gate never accepts, so the published K must stay the saved one throughout
    node = in_process_node(ros_ctx, {**TINY, "model_path": str(tiny_model), "calibration_file": str(calib),
                                     "min_loss_gain": 1.0, "queue_size": 100}, start=False)
    node.start(threads=True)
    ex, t = spinning
    ex.add_node(node)
    t.start()
    try:
        node._on_info(info_msg(*NOMINAL))
        for i, f in enumerate(frames):
            node._on_image(image_msg(f, 1.0 + 0.1 * i))
            if i == 0:
                wait_for(lambda: node.session.supervisor.restarts["ingest"] == 1, 10, what="ingest thread restart")

        def errored():
            d = node.diagnostics_values()
            return d if d[0] == 2 and "worker thread failed" in d[1] else None
        level, message, values = wait_for(errored, 30, what="ERROR on /diagnostics from the worker fault")
        assert "RuntimeError: injected fault in round" in message and values["fx"] == f"{SAVED.fx:.3f}"
        wait_for(lambda: node.session.calibrator is not None and node.session.calibrator.rounds >= 1 and not node.session.supervisor.faults, 60,
                 what="recovery")
        level, message, values = node.diagnostics_values()
        assert level == 0 and values["worker_restarts"] == "2" and values["ingest_restarts"] == "1"
        assert {round(m.k[0], 6) for m in node.sent} == {SAVED.fx}          # only ever the last good K
        assert PinholeCamera.load_yaml(calib) == SAVED
        assert len([x for _, x in node.session.log.recent if "worker thread failed" in x]) == 2
    finally:
        node.stop()
        ex.remove_node(node)
        node.destroy_node()
    assert not any(th.is_alive() for th in node.session.supervisor.threads.values())


def test_an_exception_in_an_executor_callback_does_not_stop_the_node(ros_ctx, spinning, tiny_model,  # noqa: F811
                                                                     tmp_path):
    node = in_process_node(ros_ctx, {**TINY, "model_path": str(tiny_model),
                                     "calibration_file": str(tmp_path / "c.yaml"), "diagnostics_period_s": 0.05},
                           start=False)
    node.start(threads=True)

    def broken():
        raise KeyError("bug in diagnostics")

    node.diagnostics_values = broken
    ex, t = spinning
    ex.add_node(node)
    t.start()
    try:
        wait_for(lambda: node.session.callback_errors >= 3, 30, what="guarded callback errors")
        lags = len(node.session.supervisor.lags)
        wait_for(lambda: len(node.session.supervisor.lags) > lags + 2, 30, what="the executor still running timers")
        node._on_info(info_msg(*NOMINAL))
        assert node.sent[-1].k[0] == NOMINAL[2] and t.is_alive()
        assert len([x for _, x in node.session.log.recent if "_publish_diagnostics failed: KeyError" in x]) == 1  # throttled
        res = node._guard(lambda req, resp: 1 / 0)(None, "response")  # a service answers with its response
        assert res == "response"
    finally:
        node.stop()
        ex.remove_node(node)
        node.destroy_node()


DIVERGE = r"""
import json, sys
import torch
import selfcal_ros.core.calibrator as C
import selfcal_ros.core.calib.nets as P
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.model import ModelConfig, SelfCalModel
from selfcal_ros.data.synthetic import generate

mode = sys.argv[1]
torch.manual_seed(0)
seq = generate("turns", frames=12, seed=0, width=320, height=96)
nominal = PinholeCamera(320, 96, 190.0, 188.0, 160.0, 48.0)
depth_fn = (lambda x: torch.full_like(x[:, :1], float("nan"))) if mode == "nan_depth" else None
calls = {"n": 0}
loss_fn = P.photometric_loss
def nan_on_third_step(*a, **k):                     # steps 1, 2 learn; step 3 diverges (first round only)
    calls["n"] += 1
    loss = loss_fn(*a, **k)
    return loss * float("nan") if calls["n"] == 3 else loss
if mode == "nan_loss":
    P.photometric_loss = nan_on_third_step
cal = C.OnlineCalibrator(SelfCalModel(ModelConfig(width=64, height=32)), nominal,
                         # the photometric estimator's steps are what nan_loss breaks (the bundle's LM only ever
                         # accepts a finite, lower cost)
                         C.CalibratorConfig(net_width=64, net_height=64,
                                            estimator="photometric" if mode == "nan_loss" else "auto"),
                         depth_fn=depth_fn)
for i, im in enumerate(seq.images):
    cal.add_frame(0.1 * i, im)
out = []
for _ in range(2):
    if not cal.ready():     # nan_depth: the learned path discarded the training triplets
        out.append({"ready": False, "buffer": len(cal.buffer), "train": len(cal.buffer.train())})
        continue
    before = cal.intrinsics.values().detach().clone()
    est = cal.run_round()
    after = cal.intrinsics.values().detach()
    out.append({"accepted": est.accepted, "reason": est.reason, "published": cal.published.as_dict(),
                "restored": bool(torch.equal(after, before)), "finite": bool(torch.isfinite(after).all()),
                "events": cal.pop_events(), "buffer": len(cal.buffer), "net_steps": cal.net_steps})
print(json.dumps(out))
"""


def _diverge(mode: str) -> list[dict]:
    """Run DIVERGE in a child process: a crash there (torch's grid_sample backward segfaults on a NaN sampling
    grid) is one failed test, not the end of the test session."""
    out = subprocess.run([sys.executable, "-c", DIVERGE, mode], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert out.returncode == 0, f"calibrator process died (rc {out.returncode}): {out.stderr[-1500:]}"
    return json.loads(out.stdout.strip().splitlines()[-1])


NOMINAL_K = {"fx": 190.0, "fy": 188.0, "cx": 160.0, "cy": 48.0}


def test_diverging_round_rolls_back_and_keeps_k():
    """A non-finite loss in the middle of a round: the round is held as 'hold: diverged', the learning state is
    what it was before the round (core: OnlineCalibrator.run_round), K unchanged; the next round learns again."""
    first, second = _diverge("nan_loss")
    assert not first["accepted"] and first["reason"].startswith("hold: diverged"), first
    assert first["restored"] and first["finite"] and first["published"] == NOMINAL_K
    assert not second["reason"].startswith("hold: diverged") and not second["restored"] and second["finite"]


def test_nan_depth_does_not_crash_and_keeps_k():
    """A depth backend that returns NaN (a broken ONNX export, fp16 overflow), under the default (window)
    estimator: no crash, nothing accepted, K and the learning state stay finite. The learned path's discard runs:
    the first round drops every training triplet (their depth is NaN) with one event, and no net takes a step."""
    first, second = _diverge("nan_depth")
    assert not first["accepted"] and first["finite"] and first["published"] == NOMINAL_K, first
    assert first["net_steps"] == 0, first
    assert any("non-finite depth discarded" in e for e in first["events"]), first["events"]
    # the discarded triplets left the buffer: no round runs on them again until new keyframes come
    assert second == {"ready": False, "buffer": second["buffer"], "train": 0}, second


def test_node_reports_a_diverged_round_and_publishes_nothing(ros_ctx, tiny_model, frames, tmp_path,  # noqa: F811
                                                             monkeypatch):
    """The node side of the row above, through the default (window) estimator: a bundle solve that ends non-finite
    (injected at the solver's result) is rolled back by the calibrator with HoldReason.DIVERGED; the node shows WARN
    on /diagnostics, counts it, logs it once, and publishes and saves nothing."""
    import math

    import gtsam

    from selfcal_ros.core.calib import window_ba
    from selfcal_ros.core.gate import HoldReason

    monkeypatch.setattr(window_ba.CalKind, "at", lambda self, values: gtsam.Cal3_S2(math.nan, math.nan, 0.0, 0.0, 0.0))
    node = in_process_node(ros_ctx, {**TINY, "model_path": str(tiny_model),
                                     "calibration_file": str(tmp_path / "c.yaml"), "queue_size": 1000})
    try:
        node._on_info(info_msg(*NOMINAL))
        sent = len(node.sent)
        for i, f in enumerate(frames):
            node._on_image(image_msg(f, 1.0 + 0.1 * i))
            node.session.ingest_pending()
            node.session.worker_step()
        assert node.session.calibrator.rounds >= 1 and node.session.code is HoldReason.DIVERGED, node.session.reason
        level, message, values = node.diagnostics_values()
        assert level == 1 and "bundle adjustment diverged" in message and values["hold_reason"] == "diverged"
        assert int(values["diverged"]) == node.session.calibrator.rounds      # every round ran off, every one counted
        assert len(node.sent) == sent and not (tmp_path / "c.yaml").exists() and not node.session.supervisor.faults
        assert node.session.published.fx == NOMINAL[2]
        assert len([x for _, x in node.session.log.recent if "diverged" in x]) == 1    # throttled: logged once
    finally:
        node.destroy_node()


WRITER = r"""
import os, signal, sys
from pathlib import Path
from selfcal_ros.core.cameras.pinhole import PinholeCamera

path, point, sig = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3])
real_fsync, real_replace = os.fsync, os.replace
calls = {"fsync": 0}

def die():
    os.kill(os.getpid(), sig)         # the signal arrives here, at this exact point of the save
    os._exit(99)                      # not reached: the signal ends the process first

def fsync(fd):                        # 1st call: the temp file's data; 2nd: the folder, after the rename
    calls["fsync"] += 1
    if point == "before_fsync" and calls["fsync"] == 1 or point == "after_rename" and calls["fsync"] == 2:
        die()
    real_fsync(fd)

def replace(src, dst):
    if point == "before_rename":
        die()
    real_replace(src, dst)

os.fsync, os.replace = fsync, replace
PinholeCamera(640, 192, 2000.0, 2000.0, 320.0, 96.0).save_yaml(path)
"""


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
@pytest.mark.parametrize("point, new", [("before_fsync", False), ("before_rename", False), ("after_rename", True)])
def test_a_kill_at_each_point_of_a_save_leaves_the_old_or_the_new_file(tmp_path, point, new, sig):
    """A writer killed at a fail point of atomic_write_bytes (injected in its own process: the temp file written
    but not synced, synced but not renamed, renamed but the folder not synced): the file on disk is the old
    calibration before the rename and the new one after, never a partial one; a temp file is left only before the
    rename, and the node's start-up removes it (RELIABILITY row 17)."""
    path = tmp_path / "cal.yaml"
    PinholeCamera(640, 192, 500.0, 500.0, 320.0, 96.0).save_yaml(path)
    out = subprocess.run([sys.executable, "-c", WRITER, str(path), point, str(int(sig))], capture_output=True,
                         text=True, timeout=60, cwd=REPO)
    assert out.returncode == -int(sig), (out.returncode, out.stderr[-2000:])    # it died by the signal, there
    assert PinholeCamera.load_yaml(path).fx == (2000.0 if new else 500.0)
    left = list(tmp_path.glob(f".{path.name}.*.tmp"))
    assert len(left) == (0 if new else 1), left


def _record(out: Path) -> dict:
    try:
        return json.loads(out.read_text())
    except (OSError, ValueError):
        return {}


def test_live_worker_faults_then_sigkill_then_sigterm(ros_env, tmp_path, tiny_model):  # noqa: F811
    calib = tmp_path / "cal.yaml"
    SAVED.save_yaml(calib)
    out = tmp_path / "w.json"
    watcher = subprocess.Popen([sys.executable, HELPER, "watch", str(out), "180"], env=ros_env)

    def start(**env) -> subprocess.Popen:
        return subprocess.Popen([str(BIN / "recalibrator"), "--ros-args", "-p", "device:=cpu",
                                 "-p", f"model_path:={tiny_model}", "-p", f"calibration_file:={calib}",
                                 "-p", "net_width:=64", "-p", "net_height:=64", "-p", "min_loss_gain:=1.0",
                                 "-p", "diagnostics_period_s:=0.1"], env={**ros_env, **env},
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    node = start(SELFCAL_FAILPOINTS="worker_round:2")
    try:
        wait_for(lambda: any(i["k"][0] == SAVED.fx for i in _record(out).get("infos", [])), 60, what="resumed K")
        feeder = subprocess.Popen([sys.executable, HELPER, "stream", "60", "10", str(W), str(H)], env=ros_env,
                                  stdout=subprocess.DEVNULL)
        diags = lambda: _record(out).get("diagnostics", [])  # noqa: E731
        err = wait_for(lambda: next((d for d in diags() if d["level"] == 2), None), 60, what="ERROR diagnostics")
        assert "worker thread failed: RuntimeError: failpoint worker_round" in err["message"]
        assert err["fx"] == f"{SAVED.fx:.3f}"                          # the last good K, while faulted
        ok = wait_for(lambda: next((d for d in diags() if d["worker_restarts"] == "2" and d["level"] == 0
                                    and int(d["rounds"]) >= 1), None), 60, what="recovered worker")
        assert ok["fault"] == ""
        feeder.wait(timeout=60)
        node.send_signal(signal.SIGKILL)                               # power cut / OOM kill
        node.wait(timeout=30)
        assert PinholeCamera.load_yaml(calib) == SAVED
        seen = len(_record(out)["infos"])
        node = start()
        wait_for(lambda: any(i["k"][0] == SAVED.fx for i in _record(out)["infos"][seen:]), 60,
                 what="K resumed after SIGKILL")
        node.send_signal(signal.SIGTERM)                               # systemd / launch stop
        log, _ = node.communicate(timeout=60)
        assert node.returncode == 0 and "Traceback" not in log, log[-2000:]
        assert PinholeCamera.load_yaml(calib) == SAVED
        assert {round(i["k"][0], 6) for i in _record(out)["infos"]} == {SAVED.fx}
    finally:
        if node.poll() is None:
            node.kill()
            node.wait()
        watcher.terminate()
        watcher.wait(timeout=30)

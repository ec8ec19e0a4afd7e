"""Reliability, file rows (RELIABILITY.md): calibration YAML that is corrupt, truncated, empty or unwritable (at
start-up and at save time), a model file that is not a checkpoint or carries a pickled payload, parameter files
with wrong types, ranges or layout.

Start-up and save cases run the node in-process (node.start(threads=False)); the bad-model case also runs live,
as its own process, since "the node stays alive and keeps publishing" is the point."""
from __future__ import annotations

import errno
import json
import pickle
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from conftest import BIN, wait_for  # noqa: E402
from ros_helper import in_process_node, info_msg  # noqa: E402
from test_node_services import HELPER, tiny_model  # noqa: E402,F401  (fixture)

from selfcal_ros.core.cameras.pinhole import PinholeCamera  # noqa: E402

SAVED = PinholeCamera(640, 192, 377.5, 371.25, 311.0, 90.5)
NOMINAL = (640, 192, 420.0, 410.0, 300.0, 100.0)


def make(ctx, model: Path, calib: Path, **params):
    return in_process_node(ctx, {"model_path": str(model), "device": "cpu", "net_width": 64, "net_height": 64,
                                 "calibration_file": str(calib), **params})


def lines(node, text: str) -> list[str]:
    found = [t for _, t in node.session.log.recent if text in t]
    assert all("\n" not in t and "Traceback" not in t for t in found)
    return found


def _full_yaml(tmp_path: Path) -> bytes:
    p = tmp_path / "full.yaml"
    SAVED.save_yaml(p)
    return p.read_bytes()


@pytest.mark.parametrize("case", ["empty", "truncated", "garbage", "binary", "nan", "not_a_mapping"])
def test_unusable_calibration_file_at_start_is_set_aside(ros_ctx, tiny_model, tmp_path, case):  # noqa: F811
    full = _full_yaml(tmp_path)
    content = {"empty": b"", "truncated": full[: len(full) // 2], "garbage": b"camera_matrix: {data: [1, 2\n",
               "binary": bytes(range(256)), "nan": full.replace(b"377.5", b".nan"),
               "not_a_mapping": b"- 1\n- 2\n"}[case]
    calib = tmp_path / "cal.yaml"
    calib.write_bytes(content)
    node = make(ros_ctx, tiny_model, calib)
    try:
        assert node.session.published is None and node.session.start_camera is None           # nothing half-read is used
        assert len(lines(node, "calibration file unusable")) == 1
        assert not calib.exists() and (tmp_path / "cal.yaml.corrupt").read_bytes() == content
        node._on_info(info_msg(*NOMINAL))
        assert node.sent[-1].k[0] == NOMINAL[2]                               # downstream gets the nominal
        assert node._srv_save(None, _Trigger()).success and PinholeCamera.load_yaml(calib).fx == NOMINAL[2]
    finally:
        node.destroy_node()


def test_interrupted_save_leftovers_are_removed_and_the_file_resumed(ros_ctx, tiny_model, tmp_path):  # noqa: F811
    calib = tmp_path / "cal.yaml"
    SAVED.save_yaml(calib)
    stale = tmp_path / ".cal.yaml.k3j4h5.tmp"
    stale.write_bytes(b"image_width: 640\nimage_he")                       # what SIGKILL mid-write leaves
    other = tmp_path / ".other.yaml.x.tmp"
    other.write_bytes(b"not ours")
    node = make(ros_ctx, tiny_model, calib)
    try:
        assert node.sent[0].k[0] == SAVED.fx and node.session.state == "resumed"
        assert not stale.exists() and other.exists()
        assert lines(node, "left by a save that was interrupted")
    finally:
        node.destroy_node()


class _Trigger:
    """A std_srvs/Trigger response stand-in for calling the service handlers directly."""
    success = False
    message = ""


@pytest.mark.parametrize("where", ["parent_is_a_file", "path_is_a_directory"])
def test_unwritable_calibration_file_is_reported_at_start_and_on_save(ros_ctx, tiny_model, tmp_path,  # noqa: F811
                                                                      where):
    if where == "parent_is_a_file":
        (tmp_path / "blocker").write_text("x")
        calib = tmp_path / "blocker" / "cal.yaml"
    else:
        calib = tmp_path / "cal.yaml"
        calib.mkdir()
    node = make(ros_ctx, tiny_model, calib)
    try:
        assert len(lines(node, "cannot be written")) == 1
        level, message, _ = node.diagnostics_values()
        assert level == 1 and "cannot be written" in message            # WARN on /diagnostics
        node._on_info(info_msg(*NOMINAL))
        assert node.sent[-1].k[0] == NOMINAL[2]                               # still published
        res = node._srv_save(None, _Trigger())
        assert not res.success and res.message.startswith("save failed: cannot save calibration to")
        assert "\n" not in res.message and node.session.save_errors == 1
    finally:
        node.destroy_node()


@pytest.mark.parametrize("fault", ["disk_full", "fsync_io_error"])
def test_save_failure_keeps_the_old_file_and_recovers(ros_ctx, tiny_model, tmp_path, monkeypatch, fault):  # noqa: F811
    import os
    import tempfile

    calib = tmp_path / "data" / "cal.yaml"
    SAVED.save_yaml(calib)
    before = calib.read_bytes()
    node = make(ros_ctx, tiny_model, calib)
    try:
        node._on_info(info_msg(*NOMINAL))
        new = PinholeCamera(640, 192, 400.0, 393.0, 310.0, 95.0)
        if fault == "disk_full":
            def broken(*a, **k):
                raise OSError(errno.ENOSPC, "No space left on device")
            monkeypatch.setattr(tempfile, "mkstemp", broken)
        else:
            def broken(fd):
                raise OSError(errno.EIO, "Input/output error")
            monkeypatch.setattr(os, "fsync", broken)
        assert not node.session.persist(new)
        assert calib.read_bytes() == before                                   # the last good file is intact
        assert [p.name for p in calib.parent.iterdir()] == ["cal.yaml"]       # no temp file left behind
        level, message, values = node.diagnostics_values()
        assert level == 1 and values["save_errors"] == "1"
        assert ("No space left" if fault == "disk_full" else "Input/output error") in message
        monkeypatch.undo()                                                    # the disk recovers
        assert node.session.persist(new) and PinholeCamera.load_yaml(calib) == new
        assert node.diagnostics_values()[0] == 0 and node.session.save_error is None
    finally:
        node.destroy_node()


class _Payload:
    """Unpickling this runs code (writes a marker file): torch.load(weights_only=True) must refuse it."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"open({str(self.marker)!r}, 'w').write('pwned')",))


def _bad_model(kind: str, tmp_path: Path) -> tuple[Path, Path]:
    import torch

    from selfcal_ros.core.model import CHECKPOINT_FORMAT

    path, marker = tmp_path / f"{kind}.pt", tmp_path / "marker"
    if kind == "garbage":
        path.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(300))
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "raw_pickle":
        path.write_bytes(pickle.dumps({"format": CHECKPOINT_FORMAT, "x": _Payload(marker)}))
    elif kind == "torch_pickle":
        torch.save({"format": CHECKPOINT_FORMAT, "config": {}, "state_dict": {}, "x": _Payload(marker)}, path)
    elif kind == "state_dict":
        torch.save({"w": torch.zeros(3)}, path)
    return path, marker


@pytest.mark.parametrize("kind", ["garbage", "empty", "raw_pickle", "torch_pickle", "state_dict", "missing"])
def test_bad_model_file_is_refused_and_the_saved_k_still_served(ros_ctx, tmp_path, kind):  # noqa: F811
    model, marker = _bad_model(kind, tmp_path)
    calib = tmp_path / "cal.yaml"
    SAVED.save_yaml(calib)
    node = make(ros_ctx, model, calib)
    try:
        assert node.sent[0].k[0] == SAVED.fx                                  # the persisted K, from the start
        assert not marker.exists()                                            # the payload never ran
        (line,) = lines(node, "no recalibration:")
        assert ("not found" if kind == "missing" else "is not a selfcal_ros checkpoint") in line
        level, message, _ = node.diagnostics_values()
        assert level == 2 and message.startswith("no recalibration:")   # ERROR on /diagnostics
        node._on_info(info_msg(*NOMINAL))
        assert node.sent[-1].k[0] == SAVED.fx and node.session.calibrator is None     # nominal does not displace it
    finally:
        node.destroy_node()


def test_pickled_model_live_node_stays_up_and_publishes(ros_env, tmp_path):
    model, marker = _bad_model("torch_pickle", tmp_path)
    calib = tmp_path / "cal.yaml"
    SAVED.save_yaml(calib)
    out = tmp_path / "w.json"
    watcher = subprocess.Popen([sys.executable, HELPER, "watch", str(out), "120"], env=ros_env)
    node = subprocess.Popen([str(BIN / "recalibrator"), "--ros-args", "-p", "device:=cpu", "-p",
                             f"model_path:={model}", "-p", f"calibration_file:={calib}", "-p",
                             "diagnostics_period_s:=0.2"], env=ros_env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)

    def record() -> dict:
        try:
            return json.loads(out.read_text())
        except (OSError, ValueError):
            return {}

    try:
        wait_for(lambda: any(i["k"][0] == SAVED.fx for i in record().get("infos", [])), 60, what="resumed K")
        diag = wait_for(lambda: next((d for d in record().get("diagnostics", []) if d["level"] == 2), None), 60,
                        what="ERROR on /diagnostics")
        assert "is not a selfcal_ros checkpoint" in diag["message"] and diag["fx"] == f"{SAVED.fx:.3f}"
        assert node.poll() is None
    finally:
        node.send_signal(signal.SIGINT)
        log, _ = node.communicate(timeout=60)
        watcher.terminate()
        watcher.wait(timeout=30)
    assert node.returncode == 0 and "Traceback" not in log and not marker.exists()
    assert len([x for x in log.splitlines() if "no recalibration" in x]) == 1


def _print_config(env: dict, params_text: str, tmp_path: Path) -> subprocess.CompletedProcess:
    path = tmp_path / "params.yaml"
    path.write_text(params_text)
    return subprocess.run([str(BIN / "recalibrator"), "--print-config", "--ros-args", "--params-file", str(path)],
                          env=env, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("body, message", [
    ("    lr_pose: fast\n", "parameter 'lr_pose' must be float, got str 'fast'"),
    ("    lr_pose: .nan\n", "parameter 'lr_pose' must be finite, got nan"),
    ("    queue_size: -3\n", "parameter 'queue_size' = -3 is out of range [1, 1000]"),
    ("    net_width: 100\n", "parameter 'net_width' = 100 must be a multiple of 32"),
    ("    camera_name: 5\n", "parameter 'camera_name' must be str, got int 5"),
    ("    steps_per_round: true\n", "parameter 'steps_per_round' must be int, got bool True"),
    (None, "parameter file {path}: expected a mapping of node names, got a list"),
])
def test_params_file_wrong_type_range_or_layout_is_one_line(ros_env, tmp_path, body, message):
    text = "- 1\n- 2\n" if body is None else "recalibrator:\n  ros__parameters:\n" + body
    out = _print_config(ros_env, text, tmp_path)
    assert out.returncode == 2
    assert out.stderr.strip() == "recalibrator: error: " + message.format(path=tmp_path / "params.yaml")


def test_params_file_int_for_float_is_taken_and_unknown_name_warned(ros_env, tmp_path):
    out = _print_config(ros_env, "recalibrator:\n  ros__parameters:\n    lr_pose: 1\n    stabilty_tol: 0.1\n",
                        tmp_path)
    assert out.returncode == 0, out.stderr
    assert "lr_pose: 1.0" in out.stderr and "unknown parameter 'stabilty_tol' ignored" in out.stderr


@pytest.mark.parametrize("text, message", [
    ("recalibrator:\n  ros__parameters:\n    steps_per_round: 2.5\n", "must be int, got float 2.5"),
    ("recalibrator:\n  ros__parameters:\n    max_deviation: 7.0\n", "is out of range"),
    ("recalibrator:\n  ros__parameters:\n    stabilty_tol: 0.1\n", "unknown parameter 'stabilty_tol'"),
    ("recalibrator: 5\n", "'recalibrator' must hold a 'ros__parameters' mapping"),
])
def test_replay_params_file_is_checked_the_same_way(tmp_path, text, message):
    from selfcal_ros.errors import UserError
    from selfcal_ros.params import load_params_yaml

    path = tmp_path / "p.yaml"
    path.write_text(text)
    with pytest.raises(UserError, match=re.escape(message)):
        load_params_yaml(str(path))

"""Shared fixtures: an isolated ROS environment per test, the shared KITTI frames, the repo's venv binaries."""
from __future__ import annotations

import itertools
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

# OpenMP threads spin while they wait; on a busy 2-core machine that made a fine-tuning round 20x slower.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

REPO = Path(__file__).resolve().parents[1]
SHARED_KITTI = REPO.parent / "shared" / "data" / "kitti_raw_2011_09_26_sfnd78"
BIN = Path(sys.executable).parent
# Domain ids 1..100 spread by pid so parallel pytest runs on one machine do not cross-talk; under pytest-xdist each
# of the W workers takes every W-th id, so two tests running at once never share one.
_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
_WORKER = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:] or 0)
_DOMAINS = 100 - 100 % _WORKERS
_domain_ids = itertools.count(_WORKER + _WORKERS * ((os.getpid() * 7) % 45), _WORKERS)


@pytest.fixture
def ros_env(tmp_path: Path) -> dict[str, str]:
    """Environment for a ROS process of this test alone: own ROS_DOMAIN_ID, HOME and log dir."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(next(_domain_ids) % _DOMAINS + 1)
    env["HOME"] = str(tmp_path / "home")
    env["ROS_LOG_DIR"] = str(tmp_path / "ros_log")
    env["PYTHONUNBUFFERED"] = "1"
    env.pop("ROS_LOCALHOST_ONLY", None)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    (tmp_path / "home").mkdir(exist_ok=True)
    return env


@pytest.fixture
def kitti_drive() -> Path:
    """The 78 shared KITTI raw frames' drive folder (skips when ../shared is absent)."""
    drive = SHARED_KITTI / "2011_09_26" / "2011_09_26_drive_sfnd_sync"
    if not drive.is_dir():
        pytest.skip(f"shared KITTI frames not found at {drive}")
    return drive


def wait_for(predicate, timeout: float, interval: float = 0.05, what: str = "condition"):
    """Poll `predicate` until it returns a truthy value or `timeout` seconds pass (then fail the test)."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(interval)


def run_cli(*args: str, env: dict | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run `selfcal ARGS...` from the venv and capture its output."""
    return subprocess.run([str(BIN / "selfcal"), *args], capture_output=True, text=True, env=env, timeout=timeout)


@pytest.fixture
def ros_ctx(ros_env, monkeypatch):
    """An rclpy context of this test alone (own domain id, HOME, log dir); no signal handlers in pytest."""
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    for k in ("HOME", "ROS_LOG_DIR", "ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
        monkeypatch.setenv(k, ros_env[k])
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(ros_env["ROS_DOMAIN_ID"]), signal_handler_options=SignalHandlerOptions.NO)
    yield ctx
    ctx.try_shutdown()

"""selfcal_ros.core imports without ROS: no rclpy (or other ROS client modules) after importing every submodule."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

SCRIPT = """
import importlib, pkgutil, sys
import selfcal_ros.core as core
names = [m.name for m in pkgutil.walk_packages(core.__path__, core.__name__ + ".")]
for n in names:
    importlib.import_module(n)
ros = sorted(m for m in sys.modules if m.split(".")[0] in ("rclpy", "rosidl_runtime_py", "rclpy_message_converter"))
print(len(names), ros)
assert not ros, ros
"""


def test_core_imports_without_rclpy():
    r = subprocess.run([sys.executable, "-c", SCRIPT], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    count = int(r.stdout.split()[0])
    assert count >= 10  # camera, geometry, losses, model, networks.* were all imported

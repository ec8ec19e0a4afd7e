"""Issue 2: the package builds with colcon, runs the way `ros2 run` resolves it, and takes its parameters."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from conftest import BIN, REPO, wait_for

# What a colcon workspace needs of this repository (no venv, caches or build outputs).
PACKAGE_ITEMS = ("selfcal_ros", "launch_configs", "resource", "package.xml", "setup.py", "setup.cfg", "README.md")

GRAPH_PROBE = textwrap.dedent("""
    import json, sys, time
    import rclpy
    from rcl_interfaces.srv import GetParameters
    rclpy.init()
    node = rclpy.create_node("graph_probe")
    deadline = time.monotonic() + 30
    while "recalibrator" not in node.get_node_names() and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.1)
    names = node.get_node_names()
    client = node.create_client(GetParameters, "/recalibrator/get_parameters")
    values = {}
    if client.wait_for_service(timeout_sec=20):
        future = client.call_async(GetParameters.Request(names=sys.argv[1:]))
        rclpy.spin_until_future_complete(node, future, timeout_sec=20)
        if future.result() is not None:
            for name, v in zip(sys.argv[1:], future.result().values):
                values[name] = [v.type, v.integer_value, v.double_value, v.string_value, v.bool_value]
    print(json.dumps({"names": names, "values": values}))
    node.destroy_node()
    rclpy.shutdown()
""")


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory) -> Path:
    """`colcon build` of a copy of the package in a fresh workspace; returns the install/ folder."""
    ws = tmp_path_factory.mktemp("ws")
    src = ws / "src" / "selfcal_ros"
    src.mkdir(parents=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info")
    for item in PACKAGE_ITEMS:
        path = REPO / item
        if path.is_dir():
            shutil.copytree(path, src / item, ignore=ignore)
        else:
            shutil.copy2(path, src / item)
    env = dict(os.environ, PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}")
    result = subprocess.run([str(BIN / "colcon"), "build", "--base-paths", "src"], cwd=ws, env=env,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return ws / "install"


def _installed_env(install: Path, env: dict[str, str]) -> dict[str, str]:
    """What `source install/setup.bash` sets for this one package."""
    prefix = install / "selfcal_ros"
    site = prefix / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    env = dict(env)
    env["AMENT_PREFIX_PATH"] = f"{prefix}{os.pathsep}{env.get('AMENT_PREFIX_PATH', '')}".rstrip(os.pathsep)
    env["PYTHONPATH"] = f"{site}{os.pathsep}{env.get('PYTHONPATH', '')}".rstrip(os.pathsep)
    return env


def _ros2_run_path(env: dict[str, str]) -> Path:
    """Resolve the executable exactly as `ros2 run selfcal_ros recalibrator` does."""
    code = ("from ament_index_python.packages import get_package_prefix; "
            "print(get_package_prefix('selfcal_ros'))")
    prefix = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60,
                            check=True).stdout.strip()
    return Path(prefix) / "lib" / "selfcal_ros" / "recalibrator"


def test_colcon_layout(colcon_install: Path):
    prefix = colcon_install / "selfcal_ros"
    assert (prefix / "lib" / "selfcal_ros" / "recalibrator").is_file()
    assert (prefix / "lib" / "selfcal_ros" / "selfcal").is_file()
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / "selfcal_ros").is_file()
    assert (prefix / "share" / "selfcal_ros" / "package.xml").is_file()
    assert (prefix / "share" / "selfcal_ros" / "launch_configs" / "default.yaml").is_file()


def test_ros2_run_starts_node_in_graph_and_sigint_exits_cleanly(colcon_install: Path, ros_env):
    env = _installed_env(colcon_install, ros_env)
    exe = _ros2_run_path(env)
    assert exe == colcon_install / "selfcal_ros" / "lib" / "selfcal_ros" / "recalibrator"
    params = REPO / "launch_configs" / "default.yaml"
    node = subprocess.Popen([str(exe), "--ros-args", "--params-file", str(params), "-p", "steps_per_round:=7",
                             "-p", "device:=cpu"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        probe = subprocess.run([sys.executable, "-c", GRAPH_PROBE, "steps_per_round", "lr_intrinsics", "device"],
                               env=env, capture_output=True, text=True, timeout=120)
        assert probe.returncode == 0, probe.stderr
        seen = json.loads(probe.stdout.strip().splitlines()[-1])
        assert "recalibrator" in seen["names"]
        # -p overrides the params file (10 there), the file's own value reaches the node too.
        assert seen["values"]["steps_per_round"][1] == 7
        assert seen["values"]["lr_intrinsics"][2] == pytest.approx(0.01)
        assert seen["values"]["device"][3] == "cpu"
    finally:
        node.send_signal(signal.SIGINT)
        out, err = node.communicate(timeout=60)
    assert node.returncode == 0, err
    assert "Traceback" not in err + out


def _print_config(*ros_args: str, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "recalibrator"), "--print-config", "--ros-args", *ros_args], env=env,
                          capture_output=True, text=True, timeout=120)


def test_params_file_and_override_reach_node(ros_env, tmp_path):
    params = tmp_path / "p.yaml"
    params.write_text("recalibrator:\n  ros__parameters:\n    steps_per_round: 25\n    stability_tol: 0.02\n")
    out = _print_config("--params-file", str(params), "-p", "stability_tol:=0.03", env=ros_env)
    assert out.returncode == 0, out.stderr
    log = out.stdout + out.stderr
    assert "steps_per_round: 25" in log
    assert "stability_tol: 0.03" in log


@pytest.mark.parametrize("override, message", [
    ("steps_per_round:=abc", "parameter 'steps_per_round' must be int, got str 'abc'"),
    ("steps_per_round:=0", "parameter 'steps_per_round' = 0 is out of range [1, 1000]"),
    ("lr_intrinsics:=2.0", "parameter 'lr_intrinsics' = 2.0 is out of range"),
    ("device:=gpu", "parameter 'device' = 'gpu' is not one of auto, cpu, cuda"),
    ("aspect_tie:=3", "parameter 'aspect_tie' must be bool"),
])
def test_bad_parameter_is_refused_in_one_line(ros_env, override, message):
    out = _print_config("-p", override, env=ros_env)
    assert out.returncode == 2
    assert message in out.stderr
    assert "Traceback" not in out.stderr
    assert len([line for line in out.stderr.splitlines() if "error" in line]) == 1


@pytest.mark.parametrize("content, message", [
    (None, "cannot read parameter file"),
    ("recalibrator:\n  ros__parameters:\n    steps_per_round: [1,\n", "is not valid YAML"),
    ("recalibrator:\n  ros__parameters:\n    steps_per_round: 2.5\n", "must be int, got float 2.5"),
])
def test_bad_params_file_is_refused_in_one_line(ros_env, tmp_path, content, message):
    path = tmp_path / "params.yaml"
    if content is not None:
        path.write_text(content)
    out = _print_config("--params-file", str(path), env=ros_env)
    assert out.returncode == 2
    assert message in out.stderr
    assert "Traceback" not in out.stderr


def test_help_works_for_both_entry_points():
    for exe in ("recalibrator", "selfcal"):
        out = subprocess.run([str(BIN / exe), "--help"], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        assert "usage:" in out.stdout


def test_every_launch_config_loads_and_the_full_ones_list_every_parameter():
    """Each parameter file is valid for the node's table; default.yaml and fisheye.yaml name all parameters, so a
    user editing one sees every knob (a parameter added to the table but not to them fails here)."""
    import yaml

    from selfcal_ros.params import SPECS, load_params_yaml

    files = {f.name: f for f in (REPO / "launch_configs").glob("*.yaml")}
    assert set(files) >= {"default.yaml", "kitti.yaml", "synthetic.yaml", "fisheye.yaml"}
    for name, f in files.items():
        load_params_yaml(str(f))
        listed = set(yaml.safe_load(f.read_text())["recalibrator"]["ros__parameters"])
        assert listed <= set(SPECS), (name, listed - set(SPECS))
        if name in ("default.yaml", "fisheye.yaml"):
            assert listed == set(SPECS), (name, set(SPECS) - listed)
    fisheye = load_params_yaml(str(files["fisheye.yaml"]))
    assert (fisheye["camera_model"], fisheye["net_width"], fisheye["net_height"]) == ("ds", 256, 192)

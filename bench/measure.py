"""Run one command in a child process and measure it the same way for every method: wall time and peak RSS.

Peak RSS is the kernel's ru_maxrss of that one process (`os.wait4`), so every method is measured like for like.
Why a launcher in between: Linux records the *old* address space's high-water mark into ru_maxrss at execve, and a
forked child's old address space is a copy of the parent's. Spawned straight from the harness (hundreds of MB
after decoding frames), every child would report at least the harness's size. So a tiny launcher (python -S,
~10 MB) is started first; it posix_spawns the real command and reports that grandchild's rusage.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path


# The launcher: spawn argv[2:], wait for it, write {"returncode", "maxrss_kib"} to argv[1], exit with its code.
_LAUNCHER = (
    "import os, sys\n"
    "pid = os.posix_spawnp(sys.argv[2], sys.argv[2:], os.environ)\n"
    "_, status, ru = os.wait4(pid, 0)\n"
    "code = os.waitstatus_to_exitcode(status)\n"
    "with open(sys.argv[1], 'w') as f:\n"
    "    f.write('{\"returncode\": %d, \"maxrss_kib\": %d}' % (code, ru.ru_maxrss))\n"
    "sys.exit(code if code >= 0 else 128 - code)\n"
)


@dataclass
class Measured:
    cmd: list[str]
    returncode: int         # -9 when killed by the timeout
    timed_out: bool
    wall_s: float
    peak_rss_mb: float      # the command's ru_maxrss (Linux reports KiB); NaN when it was killed
    stdout: str
    stderr: str

    def tail(self, n: int = 800) -> str:
        """The last `n` characters of stderr (else stdout): enough to say why a run failed."""
        text = (self.stderr.strip() or self.stdout.strip())
        return text[-n:]


def run_measured(cmd: list[str], timeout_s: float, log_dir: Path, env: dict[str, str] | None = None,
                 cwd: str | Path | None = None) -> Measured:
    """Run `cmd`, wait for it with `os.wait4` (to get its rusage), kill its process group after `timeout_s`.

    stdout/stderr go to files in `log_dir` rather than pipes: a chatty child can then never block on a full pipe
    while we sit in wait4.
    """
    log_dir.mkdir(parents=True, exist_ok=True)
    out_path, err_path = log_dir / "stdout.txt", log_dir / "stderr.txt"
    usage_path = log_dir / "rusage.json"
    usage_path.unlink(missing_ok=True)
    timed_out = threading.Event()
    launcher = [sys.executable, "-S", "-c", _LAUNCHER, str(usage_path), *[str(c) for c in cmd]]
    with open(out_path, "wb") as out, open(err_path, "wb") as err:
        t0 = time.perf_counter()
        # Own session so the timeout can end the launcher and the command (same process group), and nothing else.
        proc = subprocess.Popen(launcher, stdout=out, stderr=err, env=env, cwd=cwd, start_new_session=True)

        def _kill() -> None:
            timed_out.set()
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

        timer = threading.Timer(timeout_s, _kill)
        timer.start()
        try:
            _, status, _ = os.wait4(proc.pid, 0)
        finally:
            timer.cancel()
        wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)  # tell Popen it is reaped, so it does not wait again
    returncode, peak_kib = proc.returncode, float("nan")
    if usage_path.is_file():  # absent when the command was killed (timeout) or could not be started
        rec = json.loads(usage_path.read_text())
        returncode, peak_kib = rec["returncode"], float(rec["maxrss_kib"])
    return Measured(cmd=[str(c) for c in cmd], returncode=returncode, timed_out=timed_out.is_set(),
                    wall_s=wall, peak_rss_mb=peak_kib / 1024.0,
                    stdout=out_path.read_text(errors="replace"), stderr=err_path.read_text(errors="replace"))


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo ('' where there is none), for the machine line of a result."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def results_header(script: str) -> dict:
    """What every bench/results/*.json records first: the git commit, the command (`script` and this process'
    arguments), the UTC date, the machine and the load average."""
    repo = Path(__file__).resolve().parents[1]
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True).stdout.strip()
    args = " ".join(f"'{a}'" if " " in a or "{" in a else a for a in sys.argv[1:])
    return {"commit": commit, "command": f"python {script} {args}".strip(),
            "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "machine": cpu_model(),
            "loadavg": os.getloadavg()}


def run_pool(fn, specs: list, workers: int = 2, hide: tuple[str, ...] = ()) -> list:
    """fn(spec) for each spec in `workers` spawned processes (a fork after torch or GTSAM ran has deadlocked),
    printing each row as JSON (less the `hide` keys) as it comes -> the rows, in spec order."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    rows = []
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as ex:
        for row in ex.map(fn, specs):
            print(json.dumps({k: v for k, v in row.items() if k not in hide}), flush=True)
            rows.append(row)
    return rows


def last_sigma_fx_pct(report: dict) -> float | None:
    """A replay report's last-round focal 1-sigma (the window estimator's, inflated as the gate reads it), % of the
    round's fx; None when no round gave one."""
    last = report["gate"][-1] if report.get("gate") else {}
    px = (last.get("excitation") or {}).get("sigma_fx_px")
    return 100 * px / last["candidate"]["fx"] if px else None


def write_results(out: str | Path, script: str, **body) -> None:
    """bench/results JSON: results_header(script) then `body`, written to `out`."""
    Path(out).write_text(json.dumps({**results_header(script), **body}, indent=1) + "\n")
    print(f"wrote {out}")


def bench_publisher(name: str, reliable: bool = False):
    """A publisher node for the node benchmarks (rclpy already initialised): (node, image publisher, camera_info
    publisher, diag), where diag is kept updated with the recalibrator's latest /diagnostics key-values. The images
    go out with sensor-data QoS (best effort), or reliable (keep last 10) when `reliable`."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, Image

    node = rclpy.create_node(name)
    img_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE) if reliable else qos_profile_sensor_data
    img_pub = node.create_publisher(Image, "/camera/image_raw", img_qos)
    info_pub = node.create_publisher(CameraInfo, "/camera/camera_info", qos_profile_sensor_data)
    diag: dict = {}
    node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: diag.update(
        {kv.key: kv.value for s in m.status if s.name.startswith("recalibrator") for kv in s.values}), 10)
    return node, img_pub, info_pub, diag

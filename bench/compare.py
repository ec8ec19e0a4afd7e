"""selfcal vs COLMAP on the same frames at the same wrong nominal K: the one benchmark command.

    .venv/bin/python bench/compare.py [--quick]

For every dataset it writes a bag (`selfcal synth`, `selfcal kitti2bag`, or the bag writer for a resized copy),
then (a) runs `selfcal replay BAG --report R.json` in a measured child process and (b) runs COLMAP (bench/colmap.py)
on the frames read back from that same bag, starting from the bag's own /camera/camera_info. Both are scored
against the bag's /ground_truth/camera_info. Results go to bench/results/compare.json, and BENCHMARKS.md is
regenerated from it and the other bench results (bench/report.py).
"""
from __future__ import annotations

import argparse
import datetime as dt
import importlib.util
import json
import math
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent
sys.path.insert(0, str(BENCH))
sys.path.insert(0, str(REPO))
from colmap import KEYS, k_error, run_colmap  # noqa: E402
from measure import cpu_model, run_measured  # noqa: E402

RESULTS = BENCH / "results"
BENCH_PARAMS = BENCH / "replay_bench.yaml"
SHARED_KITTI = REPO.parent / "shared" / "data" / "kitti_raw_2011_09_26_sfnd78"
KITTI_DRIVE = SHARED_KITTI / "2011_09_26" / "2011_09_26_drive_sfnd_sync"
NOMINAL_ERROR = 0.10
THREADS = 2  # the machine's core count; both methods get the same


@dataclass
class Dataset:
    """One row of the benchmark. kind: synth | kitti. scale: KITTI frames resized by this factor."""
    name: str
    kind: str
    width: int
    height: int
    frames: int
    motion: str = ""
    seed: int = 0
    scale: float = 1.0
    skipped: str | None = None
    notes: list[str] = field(default_factory=list)


def datasets(quick: bool) -> list[Dataset]:
    """The benchmark's datasets, most informative first (a run cut short by the time budget loses the tail).

    Full: turns x 3 seeds, straight, KITTI, each at two resolutions. Quick: turns seed 0 and straight at the
    first resolution and the first 30 KITTI frames at half size."""
    n = 20 if quick else 30
    first, second = (640, 192), (1280, 384)
    kitti_first = (1242, 375) if not quick else (621, 188)

    def kitti(size: tuple[int, int]) -> Dataset:
        d = Dataset(f"kitti-sfnd78-{size[0]}x{size[1]}", "kitti", size[0], size[1], 30 if quick else 78, "drive",
                    0, size[0] / 1242)
        if not KITTI_DRIVE.is_dir():
            d.skipped = f"shared KITTI frames not found at {KITTI_DRIVE}"
        return d

    def synth(motion: str, seed: int, size: tuple[int, int]) -> Dataset:
        return Dataset(f"synth-{motion}-s{seed}-{size[0]}x{size[1]}", "synth", size[0], size[1], n, motion, seed)

    if quick:
        return [synth("turns", 0, first), synth("straight", 0, first), kitti(kitti_first)]
    return [synth("turns", 0, first), synth("straight", 0, first), kitti(kitti_first), synth("turns", 1, first),
            synth("turns", 2, first), synth("turns", 0, second), synth("straight", 0, second), kitti((621, 188)),
            synth("turns", 1, second), synth("turns", 2, second)]


# ---------------------------------------------------------------------------------------------- data


def selfcal_cmd() -> list[str]:
    exe = Path(sys.executable).parent / "selfcal"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "selfcal_ros.cli"]


def make_bag(d: Dataset, work: Path, env: dict[str, str]) -> Path:
    """Write the dataset's bag (nominal = truth off by NOMINAL_ERROR per parameter, seeded)."""
    bag = work / f"{d.name}.mcap"
    if d.kind == "synth":
        cmd = [*selfcal_cmd(), "synth", str(bag), "--motion", d.motion, "--nominal-error", str(NOMINAL_ERROR),
               "--seed", str(d.seed), "--frames", str(d.frames), "--width", str(d.width), "--height", str(d.height)]
        _check_run(cmd, env)
        return bag
    if d.width == 1242 and d.frames >= 78:
        _check_run([*selfcal_cmd(), "kitti2bag", str(KITTI_DRIVE), str(bag), "--nominal-error",
                    str(NOMINAL_ERROR), "--seed", str(d.seed)], env)
        return bag
    # A resized / shortened copy: the same frames and calibration through the bag writer, K scaled with the image.
    import cv2

    from selfcal_ros.data.bags import write_sequence_bag
    from selfcal_ros.core.cameras.pinhole import PinholeCamera
    from selfcal_ros.data.camerainfo import camera_info_dict, perturb_K
    from selfcal_ros.data.kitti import load_drive

    drive = load_drive(KITTI_DRIVE, 2)
    size = (d.width, d.height)
    K = PinholeCamera.from_K(drive.K, drive.width, drive.height).scaled(*size).K
    frames = ((int(s), cv2.resize(img, size, interpolation=cv2.INTER_AREA))
              for s, img, _ in zip(drive.stamps_ns, drive.images(), range(d.frames)))
    write_sequence_bag(bag, frames, camera_info_dict(perturb_K(K, NOMINAL_ERROR, d.seed), *size, drive.frame_id),
                       camera_info_dict(K, *size, drive.frame_id), frame_id=drive.frame_id)
    return bag


def _check_run(cmd: list[str], env: dict[str, str]) -> None:
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:3])} failed ({p.returncode}): {p.stderr.strip()[-400:]}")


def k_dict(info: dict | None) -> dict[str, float] | None:
    """{"fx", "fy", "cx", "cy"} of a CameraInfo plain-data dict."""
    if info is None:
        return None
    k = info["k"]
    return {"fx": float(k[0]), "fy": float(k[4]), "cx": float(k[2]), "cy": float(k[5])}


# ---------------------------------------------------------------------------------------------- methods


def replay_available() -> str | None:
    """None when `selfcal replay` exists, else why not."""
    try:
        found = importlib.util.find_spec("selfcal_ros.commands.replay") is not None
    except ImportError as e:
        return f"selfcal_ros.commands.replay cannot be imported: {e}"
    return None if found else "`selfcal replay` is not available yet (selfcal_ros/commands/replay.py missing)"


def run_selfcal(bag: Path, truth: dict[str, float] | None, work: Path, env: dict[str, str], timeout_s: float,
                extra_args: list[str]) -> dict[str, Any]:
    """`selfcal replay BAG --report R.json` measured in a child; the report is scored against `truth`."""
    why = replay_available()
    if why:
        return {"ran": False, "reason": why, "produced_calibration": False, "error": None}
    report = work / "replay_report.json"
    report.unlink(missing_ok=True)
    cmd = [*selfcal_cmd(), "replay", str(bag), "--report", str(report), *extra_args]
    m = run_measured(cmd, timeout_s=timeout_s, log_dir=work / "replay_log", env=env, cwd=REPO)
    out: dict[str, Any] = {"ran": True, "wall_s": m.wall_s, "peak_rss_mb": m.peak_rss_mb, "returncode": m.returncode,
                           "timed_out": m.timed_out, "command": " ".join(cmd), "reproj_px": None}
    if m.returncode != 0 or not report.is_file():
        why = f"timed out after {timeout_s:.0f} s" if m.timed_out else f"exit {m.returncode}: {m.tail(400)}"
        out.update(reason=f"selfcal replay failed ({why})", produced_calibration=False, error=None, final=None)
        return out
    rep = json.loads(report.read_text())
    final, initial = rep.get("final"), rep.get("initial")
    gate = rep.get("gate") or []
    moved = bool(final) and bool(initial) and any(abs(final[k] - initial[k]) > 1e-9 for k in KEYS)
    out.update(final=final, initial=initial, frames=rep.get("frames"), steps=rep.get("steps"),
               keyframes=rep.get("keyframes"),
               report_wall_s=rep.get("wall_s"), accepted=sum(1 for g in gate if g.get("accepted")),
               rounds=rep.get("rounds", len(gate)), published=len(rep.get("published") or []),
               last_reason=(gate[-1].get("reason") if gate else None), report_error=rep.get("error"))
    # A calibration = the gate accepted a K that differs from the nominal; only "final" is scored either way.
    ok = bool(final) and all(isinstance(final.get(k), (int, float)) and math.isfinite(final[k]) for k in KEYS)
    out["produced_calibration"] = ok and moved and out["accepted"] > 0
    out["reason"] = "" if out["produced_calibration"] else (
        f"no accepted calibration ({out['last_reason'] or 'no round ran'})")
    out["error"] = k_error(final, truth) if ok else None
    if gate:  # the last round's view of the motion: which parameters it could observe
        out["excitation"] = gate[-1].get("excitation")
        out["observable"] = gate[-1].get("observable")
        out["candidates"] = [g.get("candidate") for g in gate]
        for axis in ("yaw", "pitch"):  # the pose net's rotation per keyframe, median over the rounds
            vals = [g["excitation"][axis] for g in gate if isinstance(g.get("excitation"), dict)
                    and isinstance(g["excitation"].get(axis), (int, float))]
            out[f"{axis}_median_deg"] = statistics.median(vals) if vals else None
        out["candidate_error"] = k_error(gate[-1].get("candidate"), truth)
    return out


def colmap_method(bag: Path, nominal: dict[str, float], truth: dict[str, float] | None, work: Path,
                  timeout_s: float, max_features: int, map_timeout_s: float | None = None) -> dict[str, Any]:
    """COLMAP on the bag's frames (decoded exactly as replay decodes them)."""
    from selfcal_ros.data.bags import read_frames

    frames = np.stack([f.image for f in read_frames(bag)])
    res = run_colmap(frames, nominal, truth, work, timeout_s=timeout_s, max_features=max_features, threads=THREADS,
                     map_timeout_s=map_timeout_s)
    res["ran"] = True
    if res.get("ok"):
        res["final"] = {k: res[k] for k in KEYS}
    return res


# ---------------------------------------------------------------------------------------------- run


def machine_info() -> dict[str, Any]:
    import cv2
    import pycolmap
    import torch

    cpu = cpu_model() or platform.processor()
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             cwd=REPO, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        rev = ""
    mem_gb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return {"cpu": cpu, "cores": os.cpu_count(), "mem_gb": round(mem_gb, 1), "os": platform.platform(),
            "python": platform.python_version(), "torch": torch.__version__, "pycolmap": pycolmap.__version__,
            "colmap": getattr(pycolmap, "COLMAP_version", ""), "numpy": np.__version__, "opencv": cv2.__version__,
            "git": rev, "cuda": bool(torch.cuda.is_available()),
            "load_average_1min": round(os.getloadavg()[0], 2)}


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Medians per method (the CPU is shared with other jobs: means would chase the noise). Errors over the
    calibrations a method produced; time and memory over its completed runs (exit 0), failures counted apart."""
    out: dict[str, Any] = {}

    def med(vals: list[float | None]) -> float | None:
        vals = [v for v in vals if v is not None and math.isfinite(v)]
        return statistics.median(vals) if vals else None

    for method in ("selfcal", "colmap"):
        ran = [r["methods"][method] for r in rows if not r.get("skipped") and r["methods"].get(method, {}).get("ran")]
        done = [m for m in ran if m.get("returncode", 0) == 0 and not m.get("timed_out")]
        errs = [m["error"] for m in done if m.get("error") and m.get("produced_calibration")]
        out[method] = {
            "runs": len(done), "failed": len(ran) - len(done),
            "calibrations": sum(1 for m in done if m.get("produced_calibration")),
            "median_abs_fx_pct": med([abs(e["fx_pct"]) for e in errs]),
            "median_abs_fy_pct": med([abs(e["fy_pct"]) for e in errs]),
            "median_abs_cx_px": med([abs(e["cx_px"]) for e in errs]),
            "median_abs_cy_px": med([abs(e["cy_px"]) for e in errs]),
            "median_wall_s": med([m.get("wall_s") for m in done]),
            "median_peak_rss_mb": med([m.get("peak_rss_mb") for m in done]),
        }
    return out


class Budget:
    """A wall-clock budget for the whole run, so the full benchmark stays bounded on a slow or shared CPU.

    Each method run gets min(its own timeout, what is left); once less than `floor_s` is left, runs are reported
    as not run (with that reason) instead of silently missing."""

    def __init__(self, total_s: float, floor_s: float = 15.0) -> None:
        self.deadline = time.monotonic() + total_s if total_s > 0 else math.inf
        self.floor_s = floor_s

    def left(self) -> float:
        return self.deadline - time.monotonic()

    def timeout(self, own_s: float) -> float | None:
        """The timeout for the next run, or None when the budget is spent."""
        left = self.left()
        return None if left < self.floor_s else min(own_s, left)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="3 small datasets, no ablation (about 3 minutes)")
    p.add_argument("--only", default="", help="comma-separated substrings: run only datasets whose name matches")
    p.add_argument("--out", type=Path, default=RESULTS / "compare.json")
    p.add_argument("--benchmarks-md", default=str(REPO / "BENCHMARKS.md"),
                   help="the Markdown file to regenerate ('' = do not write it)")
    p.add_argument("--workdir", type=Path, default=None, help="keep bags and COLMAP models here (default: temp)")
    p.add_argument("--frames", type=int, default=None, help="override every dataset's frame count")
    p.add_argument("--max-features", type=int, default=2048, help="SIFT features per image for COLMAP")
    p.add_argument("--replay-args", default=f"--params {BENCH_PARAMS.relative_to(REPO)}",
                   help="extra arguments for `selfcal replay` (default: '--params bench/replay_bench.yaml', the "
                   "node defaults with a lighter replay schedule)")
    p.add_argument("--timeout", type=float, default=300.0, help="per method and dataset, seconds")
    p.add_argument("--colmap-map-timeout", type=float, default=None,
                   help="stop COLMAP's incremental mapping after this many s and report the largest model so far "
                   "(degenerate forward motion otherwise spends minutes seeding tiny models; default 90, quick 30; "
                   "0 = no limit)")
    p.add_argument("--budget", type=float, default=None,
                   help="wall-clock budget of the whole run in s (default 900, quick 180; 0 = none)")
    p.add_argument("--no-diagnose", action="store_true", help="skip the diagnosis runs (bench/diagnose.py)")
    a = p.parse_args(argv)

    t_start = time.perf_counter()
    total = a.budget if a.budget is not None else (180.0 if a.quick else 900.0)
    if a.colmap_map_timeout is None:
        a.colmap_map_timeout = 30.0 if a.quick else 90.0
    # The diagnosis gets the last third of the budget (quick: it only re-maps COLMAP); the table comes first.
    diag_share = 0.0 if a.no_diagnose or total <= 0 else total / (6 if a.quick else 3)
    budget = Budget(total - diag_share if total > 0 else 0)
    env = dict(os.environ)
    # Same thread budget for both methods; torch, OpenMP and BLAS otherwise each size pools to the core count.
    env.update(OMP_NUM_THREADS=str(THREADS), MKL_NUM_THREADS=str(THREADS), PYTHONUNBUFFERED="1")
    env.setdefault("ROS_LOG_DIR", str(Path(tempfile.gettempdir()) / "selfcal_bench_roslog"))
    work_root = a.workdir or Path(tempfile.mkdtemp(prefix="selfcal_compare_"))
    work_root.mkdir(parents=True, exist_ok=True)
    sets = datasets(a.quick)
    if a.only:
        keys = [s for s in a.only.split(",") if s]
        sets = [d for d in sets if any(k in d.name for k in keys)]
    rows: list[dict[str, Any]] = []
    try:
        for d in sets:
            if a.frames:
                d.frames = a.frames
            rows.append(run_dataset(d, work_root / d.name, env, a, budget))
            print(_one_line(rows[-1]), flush=True)
        doc = {"meta": {**machine_info(), "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
                        "command": " ".join([".venv/bin/python", "bench/compare.py", *(argv or sys.argv[1:])]),
                        "quick": a.quick, "nominal_error": NOMINAL_ERROR, "threads": THREADS,
                        "replay_args": a.replay_args, "max_features": a.max_features, "budget_s": total},
               "datasets": rows, "summary": summarise(rows)}
        if not a.no_diagnose:
            import diagnose

            doc["diagnosis"] = diagnose.run_all(rows, work_root, quick=a.quick,
                                                budget_s=budget.left() + diag_share if total > 0 else 0.0,
                                                replay_args=a.replay_args.split())
        doc["meta"]["total_wall_s"] = time.perf_counter() - t_start
        doc["meta"]["load_average_1min_end"] = round(os.getloadavg()[0], 2)
        a.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = a.out.with_suffix(".tmp")
        tmp.write_text(json.dumps(doc, indent=1, default=_json_default))
        tmp.replace(a.out)
        print(f"wrote {a.out}")
        if a.benchmarks_md:
            import report

            report.write_benchmarks(Path(a.benchmarks_md), RESULTS, compare_path=a.out)
            print(f"wrote {a.benchmarks_md}")
    finally:
        if a.workdir is None:
            shutil.rmtree(work_root, ignore_errors=True)
    return 0


def run_dataset(d: Dataset, work: Path, env: dict[str, str], a: argparse.Namespace,
                budget: Budget) -> dict[str, Any]:
    """Both methods on one dataset; a failure of one never hides the other."""
    row: dict[str, Any] = {"name": d.name, "kind": d.kind, "motion": d.motion, "seed": d.seed, "width": d.width,
                           "height": d.height, "frames": d.frames, "skipped": d.skipped, "methods": {}}
    if d.skipped:
        return row
    if budget.timeout(a.timeout) is None:
        row["skipped"] = "time budget spent (rerun with --budget 0 or --only)"
        return row
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    try:
        bag = make_bag(d, work, env)
        from selfcal_ros.data.bags import INFO_TOPIC, TRUTH_TOPIC, read_camera_info

        nominal, truth = k_dict(read_camera_info(bag, INFO_TOPIC)), k_dict(read_camera_info(bag, TRUTH_TOPIC))
    except Exception as e:  # noqa: BLE001 - a dataset that cannot be built is reported, the rest still run
        row["skipped"] = f"could not build the dataset: {e}"
        return row
    row.update(nominal=nominal, truth=truth, nominal_error=k_error(nominal, truth), bag=str(bag))
    # COLMAP first: it is the cheaper of the two, so a spent budget cuts selfcal's run, which then says so.
    t = budget.timeout(a.timeout)
    row["methods"]["colmap"] = (colmap_method(bag, nominal, truth, work / "colmap", t, a.max_features,
                                              a.colmap_map_timeout or None) if t else _not_run("time budget spent"))
    t = budget.timeout(a.timeout)
    row["methods"]["selfcal"] = (run_selfcal(bag, truth, work / "selfcal", env, t, a.replay_args.split()) if t
                                 else _not_run("time budget spent"))
    return row


def _not_run(reason: str) -> dict[str, Any]:
    return {"ran": False, "reason": reason, "produced_calibration": False, "error": None}


def _one_line(row: dict[str, Any]) -> str:
    if row.get("skipped"):
        return f"{row['name']}: skipped ({row['skipped']})"
    parts = [row["name"]]
    for name, m in row["methods"].items():
        e = m.get("error")
        err = (f"fx {e['fx_pct']:+.2f}% fy {e['fy_pct']:+.2f}% cx {e['cx_px']:+.1f} cy {e['cy_px']:+.1f}"
               if e else (m.get("reason") or "no calibration"))
        parts.append(f"{name}: {err} [{m.get('wall_s', 0) or 0:.0f} s]")
    return " | ".join(parts)


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


if __name__ == "__main__":
    sys.exit(main())

"""COLMAP (pycolmap 4.2.1) as the targetless self-calibration baseline for `bench/compare.py`.

SIFT features -> sequential (or, for small sets, exhaustive) matching -> incremental mapping with ONE shared PINHOLE
camera that starts at the same wrong nominal K the online calibrator gets, and whose fx, fy, cx, cy are refined by
bundle adjustment. Returns fx/fy/cx/cy, mean reprojection error, registered images, wall time and peak RSS.

The mapping itself runs in a child process (`python bench/colmap.py --images DIR ...`): the parent measures its wall
time and ru_maxrss exactly as it measures `selfcal replay`, and a COLMAP crash cannot take the harness with it.
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH))
from measure import run_measured  # noqa: E402  (bench/ is a script folder, not a package)

KEYS = ("fx", "fy", "cx", "cy")
EXHAUSTIVE_MAX_IMAGES = 40  # all pairs is ~N^2/2 matches: cheap and most robust up to here, sequential beyond
# A model holding fewer frames than this is a fragment, not a calibration of the sequence: on degenerate motion
# COLMAP leaves dozens of 3-8 frame models whose free intrinsics are meaningless (fx +665 % on KITTI).
MIN_REGISTERED_FRACTION = 0.5
# COLMAP puts the centre of the top-left pixel at (0.5, 0.5); ROS/OpenCV/KITTI put it at (0, 0). Without this shift
# COLMAP's cx, cy would be "wrong" by half a pixel before it did anything.
COLMAP_PIXEL_OFFSET = 0.5


CAMERA_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "OPENCV")  # the last two with a lens


def to_colmap(k: dict[str, float], model: str = "PINHOLE") -> list[float]:
    """COLMAP params in its pixel convention from an OpenCV-convention dict (SIMPLE_PINHOLE: f = sqrt(fx fy))."""
    pp = [k["cx"] + COLMAP_PIXEL_OFFSET, k["cy"] + COLMAP_PIXEL_OFFSET]
    if model == "SIMPLE_PINHOLE":
        return [math.sqrt(k["fx"] * k["fy"]), *pp]
    if model == "SIMPLE_RADIAL":       # f, cx, cy, k (the lens starts at none)
        return [math.sqrt(k["fx"] * k["fy"]), *pp, k.get("k1", 0.0)]
    if model == "OPENCV":              # fx, fy, cx, cy, k1, k2, p1, p2
        return [k["fx"], k["fy"], *pp, *(k.get(n, 0.0) for n in ("k1", "k2", "p1", "p2"))]
    return [k["fx"], k["fy"], *pp]


def from_colmap(params: Any, model: str = "PINHOLE") -> dict[str, float]:
    """OpenCV-convention {"fx", "fy", "cx", "cy"} (plus the lens: "k1", ...) from COLMAP PINHOLE (4),
    SIMPLE_PINHOLE (3), SIMPLE_RADIAL (4: f, cx, cy, k) or OPENCV (8) params."""
    v = [float(x) for x in params]
    lens: dict[str, float] = {}
    if len(v) == 8:
        lens = dict(zip(("k1", "k2", "p1", "p2"), v[4:]))
        v = v[:4]
    elif len(v) == 4 and model == "SIMPLE_RADIAL":
        lens = {"k1": v[3]}
        v = [v[0], v[0], v[1], v[2]]
    fx, fy, cx, cy = v if len(v) == 4 else (v[0], v[0], v[1], v[2])
    return {"fx": fx, "fy": fy, "cx": cx - COLMAP_PIXEL_OFFSET, "cy": cy - COLMAP_PIXEL_OFFSET, **lens}


def k_error(est: dict[str, float] | None, truth: dict[str, float] | None) -> dict[str, float] | None:
    """Signed error of `est` vs `truth`: fx/fy in % of the truth, cx/cy in px (the replay report's convention)."""
    if not est or not truth or not all(_finite(est.get(k)) for k in KEYS):
        return None
    return {"fx_pct": 100.0 * (est["fx"] - truth["fx"]) / truth["fx"],
            "fy_pct": 100.0 * (est["fy"] - truth["fy"]) / truth["fy"],
            "cx_px": est["cx"] - truth["cx"], "cy_px": est["cy"] - truth["cy"]}


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


def write_frames(frames: np.ndarray, image_dir: Path) -> list[str]:
    """Write (N, H, W, 3) uint8 RGB frames as lossless PNGs named in time order; returns the names."""
    import cv2

    image_dir.mkdir(parents=True, exist_ok=True)
    names = []
    for i, img in enumerate(frames):
        name = f"{i:06d}.png"
        if not cv2.imwrite(str(image_dir / name), np.ascontiguousarray(img[..., ::-1])):  # cv2 wants BGR
            raise OSError(f"could not write {image_dir / name}")
        names.append(name)
    return names


def calibrate(image_dir: Path, nominal: dict[str, float], workdir: Path, *, matcher: str = "auto",
              max_features: int = 2048, threads: int = 2, seed: int = 0,
              refine_principal_point: bool = True, first_octave: int = 0, refine: str = "all",
              reuse_db: bool = False, map_timeout_s: float | None = None,
              camera_model: str = "PINHOLE") -> dict[str, Any]:
    """Run the COLMAP pipeline in this process. Returns the result dict (see module docstring); never raises for
    a reconstruction that fails, it reports `ok: False` with the reason instead.

    refine: "all" = intrinsics refined in bundle adjustment (the benchmark), "none" = held at `nominal` (the
    diagnosis: what reprojection error does a given K reach?). reuse_db: keep workdir/database.db's features and
    matches (same images) and only reset the camera and map again. camera_model: PINHOLE (the benchmark) or
    SIMPLE_PINHOLE (one focal length: the diagnosis of fy observability, like selfcal's aspect tie)."""
    import pycolmap

    pycolmap.set_random_seed(seed)
    workdir.mkdir(parents=True, exist_ok=True)
    db_path = workdir / "database.db"
    reuse_db = reuse_db and db_path.is_file()
    if not reuse_db:
        db_path.unlink(missing_ok=True)
    names = sorted(p.name for p in image_dir.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    result: dict[str, Any] = {"ok": False, "reason": "", "images": len(names), "registered": 0, "points3D": 0,
                              "reproj_px": None, "models": 0, "timing": {}, **{k: None for k in KEYS}}
    if len(names) < 3:
        result["reason"] = f"only {len(names)} images in {image_dir}"
        return result

    # One camera for every frame (CameraMode.SINGLE), starting at the nominal K; the camera_params string also
    # sets has_prior_focal_length, so COLMAP starts from it instead of guessing f from the image size.
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    reader.camera_params = ",".join(f"{v:.9g}" for v in to_colmap(nominal, camera_model))
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    extraction.use_gpu = False
    extraction.sift.max_num_features = max_features
    # COLMAP's default -1 upsamples every image 2x first (4x the work) for small-scale features; at driving
    # resolutions the native scale has plenty, and the 2-core budget does not allow the 4x.
    extraction.sift.first_octave = first_octave
    t0 = time.perf_counter()
    if not reuse_db:
        pycolmap.extract_features(db_path, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
    result["timing"]["extract_s"] = time.perf_counter() - t0

    # Make the prior explicit rather than relying on the reader's behaviour for camera_params.
    db = pycolmap.Database.open(db_path)
    cameras = db.read_all_cameras()
    if len(cameras) != 1:
        db.close()
        result["reason"] = f"expected one shared camera, the database has {len(cameras)}"
        return result
    cam = cameras[0]
    cam.model = getattr(pycolmap.CameraModelId, camera_model)  # a reused database may hold another model
    cam.params = np.array(to_colmap(nominal, camera_model), dtype=np.float64)
    cam.has_prior_focal_length = True
    db.update_camera(cam)
    result["has_prior_focal_length"] = bool(db.read_all_cameras()[0].has_prior_focal_length)
    db.close()

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    matching.use_gpu = False
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = seed
    use_exhaustive = matcher == "exhaustive" or (matcher == "auto" and len(names) <= EXHAUSTIVE_MAX_IMAGES)
    result["matcher"] = "exhaustive" if use_exhaustive else "sequential"
    t0 = time.perf_counter()
    if not reuse_db and use_exhaustive:
        pycolmap.match_exhaustive(db_path, matching_options=matching, verification_options=verification,
                                  device=pycolmap.Device.cpu)
    elif not reuse_db:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = 10            # neighbours 1..10, plus 2^k with quadratic_overlap: wide baselines too
        pairing.quadratic_overlap = True
        pairing.num_threads = threads
        pycolmap.match_sequential(db_path, matching_options=matching, pairing_options=pairing,
                                  verification_options=verification, device=pycolmap.Device.cpu)
    result["timing"]["match_s"] = time.perf_counter() - t0

    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = threads
    options.random_seed = seed
    options.multiple_models = True      # keep going after a break; we report the largest model
    options.min_model_size = 3
    options.ba_refine_focal_length = refine == "all"
    options.ba_refine_principal_point = refine == "all" and refine_principal_point
    # PINHOLE has none; a lens model (SIMPLE_RADIAL, OPENCV) refines its distortion with the focal
    options.ba_refine_extra_params = refine == "all" and camera_model in ("SIMPLE_RADIAL", "OPENCV")
    options.extract_colors = False
    if map_timeout_s:
        # Bounds the full benchmark on hard sequences (KITTI's near-stationary tail spawns many tiny models).
        options.max_runtime_seconds = int(math.ceil(map_timeout_s))
    # Intrinsics move in bundle adjustment only (what is measured), not per image during registration.
    options.mapper.abs_pose_refine_focal_length = False
    options.mapper.abs_pose_refine_extra_params = False
    # Driving is mostly forward motion with small triangulation angles: COLMAP's defaults (reject pairs whose
    # motion is > 95 % forward, need 16 deg) found no initial pair on the synthetic street, or seeded a 2-3 image
    # model whose free PINHOLE intrinsics ran away (fx +182 %). Relaxed, the same data registers every frame.
    options.mapper.init_max_forward_motion = 1.0
    options.mapper.init_min_tri_angle = 4.0
    t0 = time.perf_counter()
    try:
        models = pycolmap.incremental_mapping(db_path, image_dir, workdir / "sparse", options=options)
    except Exception as e:  # noqa: BLE001 - pycolmap raises plain RuntimeError; the reason is what we report
        result["timing"]["map_s"] = time.perf_counter() - t0
        result["reason"] = f"incremental mapping failed: {e}"
        return result
    result["timing"]["map_s"] = time.perf_counter() - t0
    result["models"] = len(models)
    if not models:
        result["reason"] = "incremental mapping registered no model (no initial pair found)"
        return result
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    cam = next(iter(rec.cameras.values()))
    est = from_colmap(cam.params, camera_model)
    fx, fy, cx, cy = (est[k] for k in KEYS)
    result.update(est, registered=int(rec.num_reg_images()),
                  points3D=int(rec.num_points3D()), reproj_px=float(rec.compute_mean_reprojection_error()))
    result["motion"] = motion_stats(rec)
    need = max(3, math.ceil(MIN_REGISTERED_FRACTION * len(names)))
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)):
        result["reason"] = "bundle adjustment returned non-finite intrinsics"
    elif result["registered"] < need:
        result["reason"] = (f"largest of {len(models)} models registers {result['registered']}/{len(names)} frames "
                            f"({result['points3D']} points): no usable calibration")
    else:
        result["ok"] = True
    return result


def motion_stats(rec: Any) -> dict[str, float | int]:
    """Median |yaw|, |pitch|, |roll| (deg per frame) between consecutive registered frames, from COLMAP's poses:
    the excitation that makes fx (yaw), fy (pitch) observable, measured without ground truth."""
    by_index = {}
    for im in rec.images.values():
        if im.has_pose:
            try:
                by_index[int(Path(im.name).stem)] = im.cam_from_world().rotation.matrix()
            except ValueError:
                continue
    rates = []
    for i, R in by_index.items():
        if i + 1 in by_index:
            R_rel = by_index[i + 1] @ R.T  # cam_{i+1} from cam_i
            rates.append(np.degrees(np.abs(_rotvec(R_rel))))
    if not rates:
        return {"pairs": 0}
    med = np.median(np.array(rates), axis=0)
    return {"pairs": len(rates), "pitch_deg": float(med[0]), "yaw_deg": float(med[1]), "roll_deg": float(med[2])}


def _rotvec(R: np.ndarray) -> np.ndarray:
    """Axis-angle (3,) of a rotation matrix (angles well below 180 deg here)."""
    angle = math.acos(max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0)))
    if angle < 1e-12:
        return np.zeros(3)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return w * angle / (2.0 * math.sin(angle))


def run_colmap(frames: np.ndarray | Path, nominal: dict[str, float], truth: dict[str, float] | None,
               workdir: Path, *, timeout_s: float = 600.0, matcher: str = "auto", max_features: int = 2048,
               threads: int = 2, seed: int = 0, refine_principal_point: bool = True,
               first_octave: int = 0, refine: str = "all", database: Path | None = None,
               map_timeout_s: float | None = None, camera_model: str = "PINHOLE") -> dict[str, Any]:
    """Calibrate with COLMAP in a measured child process.

    frames: (N, H, W, 3) uint8 RGB in time order, or a folder of images whose sorted names are the time order.
    nominal / truth: {"fx", "fy", "cx", "cy"} at the frames' resolution. Returns the child's result plus
    `wall_s`, `peak_rss_mb`, `error` (vs truth, None without a calibration) and `produced_calibration`.
    database: an earlier run's database.db of the same images, to map again without re-extracting/matching.
    """
    workdir.mkdir(parents=True, exist_ok=True)
    if database is not None:
        shutil.copyfile(database, workdir / "database.db")
    if isinstance(frames, np.ndarray):
        image_dir = workdir / "images"
        write_frames(frames, image_dir)
    else:
        image_dir = Path(frames)
    out = workdir / "colmap_result.json"
    out.unlink(missing_ok=True)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--images", str(image_dir), "--workdir", str(workdir),
           "--out", str(out), "--nominal", *(repr(float(nominal[k])) for k in KEYS), "--matcher", matcher,
           "--max-features", str(max_features), "--threads", str(threads), "--seed", str(seed),
           "--first-octave", str(first_octave), "--refine", refine, "--camera-model", camera_model]
    if database is not None:
        cmd.append("--reuse-db")
    if map_timeout_s:
        cmd += ["--map-timeout", str(map_timeout_s)]
    if not refine_principal_point:
        cmd.append("--fix-principal-point")
    m = run_measured(cmd, timeout_s=timeout_s, log_dir=workdir / "log")
    if out.is_file():
        result = json.loads(out.read_text())
    else:
        why = f"timed out after {timeout_s:.0f} s" if m.timed_out else f"exit {m.returncode}: {m.tail(300)}"
        result = {"ok": False, "reason": f"COLMAP child produced no result ({why})", **{k: None for k in KEYS}}
    result.update(wall_s=m.wall_s, peak_rss_mb=m.peak_rss_mb, returncode=m.returncode, timed_out=m.timed_out)
    est = {k: result.get(k) for k in KEYS}
    result["produced_calibration"] = bool(result.get("ok"))
    # Scored only when it is a calibration; a fragment's numbers are kept (error_unusable) for the record.
    result["error"] = k_error(est, truth) if result["produced_calibration"] else None
    if not result["produced_calibration"]:
        result["error_unusable"] = k_error(est, truth)
    return result


def main(argv: list[str] | None = None) -> int:
    """Child entry point: calibrate one image folder and write the result JSON."""
    p = argparse.ArgumentParser(description="COLMAP self-calibration of one image sequence (bench child)")
    p.add_argument("--images", type=Path, required=True)
    p.add_argument("--workdir", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--nominal", type=float, nargs=4, required=True, metavar=("FX", "FY", "CX", "CY"))
    p.add_argument("--matcher", choices=("auto", "exhaustive", "sequential"), default="auto")
    p.add_argument("--max-features", type=int, default=2048)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fix-principal-point", action="store_true")
    p.add_argument("--first-octave", type=int, default=0)
    p.add_argument("--refine", choices=("all", "none"), default="all")
    p.add_argument("--reuse-db", action="store_true")
    p.add_argument("--camera-model", choices=CAMERA_MODELS, default="PINHOLE")
    p.add_argument("--map-timeout", type=float, default=None, help="stop incremental mapping after this many s")
    a = p.parse_args(argv)
    result = calibrate(a.images, dict(zip(KEYS, a.nominal)), a.workdir, matcher=a.matcher,
                       max_features=a.max_features, threads=a.threads, seed=a.seed,
                       refine_principal_point=not a.fix_principal_point, first_octave=a.first_octave,
                       refine=a.refine, reuse_db=a.reuse_db, map_timeout_s=a.map_timeout,
                       camera_model=a.camera_model)
    tmp = a.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(a.out)  # the parent reads either a whole result or none
    return 0


if __name__ == "__main__":
    sys.exit(main())

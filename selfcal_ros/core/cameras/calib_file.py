"""ROS camera_info YAML files (camera_info_manager's format): read with validation, write atomically."""
from __future__ import annotations

from pathlib import Path

import yaml

from selfcal_ros.core.cameras.pinhole import PinholeCamera, finite_value
from selfcal_ros.core.files import atomic_write_text
from selfcal_ros.errors import UserError


def _matrix(doc: dict, key: str, rows: int, cols: int | None, path: Path) -> list[float]:
    m = doc.get(key)
    if not isinstance(m, dict) or not isinstance(m.get("data"), list):
        raise UserError(f"{path}: '{key}' must be a mapping with a 'data' list")
    data = m["data"]
    if cols is not None and len(data) != rows * cols:
        raise UserError(f"{path}: '{key}' must hold {rows * cols} values, got {len(data)}")
    return [finite_value(f"{key} entry", x) for x in data]


def read_camera_info_yaml(path: str | Path) -> dict:
    """A ROS camera_info YAML file -> CameraInfo plain data plus "camera_name" (UserError on bad content)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise UserError(f"camera_info file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"cannot read camera_info file {path}: {e}") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise UserError(f"{path} is not valid YAML: {str(e).splitlines()[0]}") from None
    if not isinstance(doc, dict):
        raise UserError(f"{path} is not a camera_info YAML file (empty or not a mapping)")
    for key in ("image_width", "image_height", "camera_matrix"):
        if key not in doc:
            raise UserError(f"{path}: missing '{key}' (truncated or not a camera_info file?)")
    k = _matrix(doc, "camera_matrix", 3, 3, path)
    d = _matrix(doc, "distortion_coefficients", 1, None, path) if "distortion_coefficients" in doc else []
    r = _matrix(doc, "rectification_matrix", 3, 3, path) if "rectification_matrix" in doc else \
        [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    p = _matrix(doc, "projection_matrix", 3, 4, path) if "projection_matrix" in doc else \
        [k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0]
    info = {"width": doc["image_width"], "height": doc["image_height"],
            "distortion_model": str(doc.get("distortion_model") or "plumb_bob"), "d": d, "k": k, "r": r, "p": p,
            "frame_id": "", "camera_name": str(doc.get("camera_name") or "")}
    PinholeCamera.from_camera_info(info)  # validates sizes and focal lengths
    info["width"], info["height"] = int(info["width"]), int(info["height"])
    return info


def write_camera_info_yaml(path: str | Path, info: dict, camera_name: str = "camera") -> None:
    """Write CameraInfo plain data as ROS camera_info YAML: temp file in the same folder, fsync, os.replace."""
    PinholeCamera.from_camera_info(info)  # refuse to persist an invalid calibration
    d = [float(x) for x in info.get("d", [])]
    doc = {"image_width": int(info["width"]), "image_height": int(info["height"]), "camera_name": camera_name,
           "camera_matrix": {"rows": 3, "cols": 3, "data": [float(x) for x in info["k"]]},
           "distortion_model": info.get("distortion_model") or "plumb_bob",
           "distortion_coefficients": {"rows": 1, "cols": len(d), "data": d},
           "rectification_matrix": {"rows": 3, "cols": 3, "data": [float(x) for x in info["r"]]},
           "projection_matrix": {"rows": 3, "cols": 4, "data": [float(x) for x in info["p"]]}}
    atomic_write_text(path, yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))

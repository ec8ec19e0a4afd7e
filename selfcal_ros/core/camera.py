"""Camera models and the pinhole camera as plain data (K at any resolution, CameraInfo fields, camera_info YAML).

`PinholeCamera` is a `Camera` (core/cameras/base.py); `CameraModel` is the torch side every Camera projects with.

Pixel convention (OpenCV/ROS): pixel (u, v) has its centre at integer coordinates, the image spans
[-0.5, W - 0.5] x [-0.5, H - 0.5]. Resizing by sx therefore maps u' + 0.5 = (u + 0.5) * sx, so
cx' = (cx + 0.5) * sx - 0.5 (not cx * sx); this matches cv2.resize / F.interpolate(align_corners=False).
"""
from __future__ import annotations

import math
import os
import tempfile
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from selfcal_ros.core.cameras.base import Camera
from selfcal_ros.core.geometry import intrinsics_inverse
from selfcal_ros.errors import UserError

PARAM_NAMES = ("fx", "fy", "cx", "cy")   # the pinhole intrinsics, in this order everywhere


class CameraModel(ABC):
    """A camera model: projection of camera-frame points to pixels and back, with a flat parameter vector.

    Parameters are (B, P) tensors in the order of `param_names`; pinhole is (fx, fy, cx, cy). New models
    (UCM, EUCM, Double Sphere) subclass this and register in `CAMERA_MODELS`.
    """

    name: str = ""
    param_names: tuple[str, ...] = ()
    shape_names: tuple[str, ...] = ()     # parameters after fx, fy, cx, cy (a fisheye's lens shape)
    shape_domain: dict[str, tuple[float, float]] = {}   # open interval where each shape parameter is defined
    # What unproject's rays pair with: "z" (rays with z = 1, times z-depth) or "range" (unit rays, times the
    # distance from the optical centre; fisheye models, which see beyond 90 degrees where z <= 0).
    depth_kind: str = "z"

    @abstractmethod
    def project(self, points: torch.Tensor, params: torch.Tensor, eps: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
        """points (B, 3, N) in the camera frame, params (B, P) -> pix (B, 2, N), valid (B, 1, N) bool."""

    @abstractmethod
    def unproject(self, pix: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        """pix (B, 2, N) -> rays (B, 3, N) scaled so that z = 1 (multiply by z-depth to get points)."""

    def unproject_valid(self, pix: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        """pix (B, 2, N) -> (B, 1, N) bool: inside the model's image domain (where unproject is defined; a
        pinhole's is the whole plane)."""
        return torch.ones_like(pix[:, :1], dtype=torch.bool)

    def transfer(self, pix: torch.Tensor, depth: torch.Tensor, T_src_tgt: torch.Tensor, params: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """Where target pixels land in a source view: pix (2, N) or (B, 2, N), depth (B, 1, N) as the model pairs it,
        T_src_tgt (B, 4, 4) -> (source pixels (B, 2, N), valid (B, 1, N): projectable). Unproject, move, project;
        a model may fold the chain (PinholeModel)."""
        X = self.unproject(pix.expand(len(params), *pix.shape[-2:]), params) * depth
        return self.project(T_src_tgt[:, :3, :3] @ X + T_src_tgt[:, :3, 3:], params)

    @abstractmethod
    def scale_params(self, params: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
        """params (B, P) for an image resized by (sx, sy) (pixel-centre convention) -> (B, P)."""

    @abstractmethod
    def param_bounds(self, width: int, height: int) -> dict[str, tuple[float, float]]:
        """name -> (scale, offset) of the sigmoid parameterisation value = sigmoid(p) * scale + offset."""

    def in_image(self, pix: torch.Tensor, width: int, height: int) -> torch.Tensor:
        """pix (B, 2, N) -> (B, 1, N) bool: inside the image extent [-0.5, W - 0.5] x [-0.5, H - 0.5]."""
        u, v = pix[:, 0:1], pix[:, 1:2]
        return (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)


class PinholeModel(CameraModel):
    """Pinhole without distortion: u = fx x / z + cx, v = fy y / z + cy."""

    name = "pinhole"
    param_names = PARAM_NAMES

    def project(self, points: torch.Tensor, params: torch.Tensor, eps: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
        z = points[:, 2:3]
        valid = z > eps
        # Clamp only the divisor so points behind the camera stay finite (they are masked out by `valid`).
        xy = points[:, :2] / z.clamp(min=eps)
        f = params[:, 0:2, None]
        c = params[:, 2:4, None]
        return xy * f + c, valid

    def unproject(self, pix: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        f = params[:, 0:2, None]
        c = params[:, 2:4, None]
        xy = (pix - c) / f
        return torch.cat([xy, torch.ones_like(xy[:, :1])], dim=1)

    def transfer(self, pix: torch.Tensor, depth: torch.Tensor, T_src_tgt: torch.Tensor, params: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        # K R K^-1 and K t fold the whole chain into one 3x3 product per pixel (cheaper than unproject + project).
        K = pinhole_K(params)
        KR = K @ T_src_tgt[:, :3, :3] @ intrinsics_inverse(K)
        Kt = K @ T_src_tgt[:, :3, 3:]
        p = (KR @ torch.cat([pix, torch.ones_like(pix[..., :1, :])], -2)) * depth + Kt
        z = p[:, 2:3]
        return p[:, :2] / z.clamp(min=1e-3), z > 1e-3

    def scale_params(self, params: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
        s = params.new_tensor([sx, sy, sx, sy])
        shift = params.new_tensor([0.0, 0.0, 0.5 * sx - 0.5, 0.5 * sy - 0.5])
        return params * s + shift

    def param_bounds(self, width: int, height: int) -> dict[str, tuple[float, float]]:
        # vidar's bounds: focal lengths in (0, H + W), principal point inside the image.
        return {"fx": (float(width + height), 0.0), "fy": (float(width + height), 0.0),
                "cx": (float(width), 0.0), "cy": (float(height), 0.0)}


def pinhole_K(params: torch.Tensor) -> torch.Tensor:
    """(B, >= 4) (fx, fy, cx, cy, ...) -> (B, 3, 3) camera matrices (differentiable)."""
    fx, fy, cx, cy = params[:, 0], params[:, 1], params[:, 2], params[:, 3]
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    return torch.stack([fx, zero, cx, zero, fy, cy, zero, zero, one], -1).view(-1, 3, 3)


CAMERA_MODELS: dict[str, type[CameraModel]] = {"pinhole": PinholeModel}


def get_camera_model(name: str) -> CameraModel:
    """The camera model registered as `name` (UserError for an unknown one)."""
    import selfcal_ros.core.fisheye  # noqa: F401  (registers ucm, eucm, ds; imported late: it imports this module)

    if name not in CAMERA_MODELS:
        raise UserError(f"unknown camera model {name!r} (known: {', '.join(sorted(CAMERA_MODELS))})")
    return CAMERA_MODELS[name]()


def _finite(name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise UserError(f"camera {name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise UserError(f"camera {name} must be finite, got {v}")
    return v


@dataclass(frozen=True)
class PinholeCamera(Camera):
    """Pinhole intrinsics at a given image size (pixels, centre-of-pixel at integer coordinates)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not float(v).is_integer() or int(v) <= 0:
                raise UserError(f"camera {name} must be a positive integer, got {v!r}")
            object.__setattr__(self, name, int(v))
        for name in PARAM_NAMES:
            object.__setattr__(self, name, _finite(name, getattr(self, name)))
        if self.fx <= 0 or self.fy <= 0:
            raise UserError(f"camera focal lengths must be > 0, got fx={self.fx} fy={self.fy}")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def as_dict(self) -> dict[str, float]:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}

    @property
    def model_name(self) -> str:
        return "pinhole"

    @property
    def camera_model(self) -> CameraModel:
        return PinholeModel()

    def jacobian(self, points: np.ndarray, step: float = 0.0) -> np.ndarray:
        """points (N, 3) -> (N, 2, 4) d pixel / d (fx, fy, cx, cy), analytic: u = fx x / z + cx, v = fy y / z + cy."""
        X = np.asarray(points, np.float64)
        out = np.zeros((len(X), 2, 4))
        out[:, 0, 0] = X[:, 0] / X[:, 2]
        out[:, 1, 1] = X[:, 1] / X[:, 2]
        out[:, 0, 2] = out[:, 1, 3] = 1.0
        return out

    @property
    def pinhole(self) -> PinholeCamera:
        """The plain K (a subclass drops what it adds, e.g. a lens)."""
        return self

    def with_values(self, values: dict[str, float]) -> PinholeCamera:
        """The same camera with the given parameters replaced (the others kept)."""
        v = {**self.as_dict(), **values}
        return PinholeCamera(self.width, self.height, v["fx"], v["fy"], v["cx"], v["cy"])

    def scaled(self, width: int, height: int) -> PinholeCamera:
        """The same camera for the image resized to (width, height)."""
        sx, sy = width / self.width, height / self.height
        return PinholeCamera(width, height, self.fx * sx, self.fy * sy,
                             (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5)

    def cropped(self, x0: int, y0: int, width: int, height: int) -> PinholeCamera:
        """The same camera for the crop image[y0:y0 + height, x0:x0 + width]."""
        return PinholeCamera(width, height, self.fx, self.fy, self.cx - x0, self.cy - y0)

    @classmethod
    def from_K(cls, K: np.ndarray | torch.Tensor | list, width: int, height: int) -> PinholeCamera:
        """From a (3, 3) camera matrix (skew ignored)."""
        K = np.asarray(K.detach().cpu() if isinstance(K, torch.Tensor) else K, dtype=np.float64)
        if K.shape != (3, 3):
            raise UserError(f"camera matrix must be 3x3, got shape {K.shape}")
        return cls(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])

    @classmethod
    def from_camera_info(cls, fields: dict) -> PinholeCamera:
        """From CameraInfo plain data {"width", "height", "k", "p", ...}; P is used when K is all zero."""
        try:
            width, height = fields["width"], fields["height"]
            k = [float(x) for x in fields.get("k") or []]
        except (KeyError, TypeError, ValueError) as e:
            raise UserError(f"camera_info is missing or has invalid fields: {e}") from None
        if len(k) != 9 or not any(k):
            p = [float(x) for x in fields.get("p") or []]
            if len(p) != 12 or not any(p):
                raise UserError("camera_info has neither a valid K (9 values) nor a valid P (12 values)")
            k = [p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]]
        return cls.from_K(np.array(k).reshape(3, 3), width, height)

    def to_camera_info(self, d: list[float] | None = None, distortion_model: str = "plumb_bob",
                       frame_id: str = "") -> dict:
        """CameraInfo plain data (sensor_msgs field names); R = I, P = [K | 0]."""
        return {"width": self.width, "height": self.height, "distortion_model": distortion_model,
                "d": [float(x) for x in (d if d is not None else [0.0] * 5)],
                "k": [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0],
                "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                "p": [self.fx, 0.0, self.cx, 0.0, 0.0, self.fy, self.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
                "frame_id": frame_id}

    @classmethod
    def load_yaml(cls, path: str | Path) -> PinholeCamera:
        """Read a ROS camera_info YAML file (camera_calibration_parsers format)."""
        return cls.from_camera_info(read_camera_info_yaml(path))

    def save_yaml(self, path: str | Path, camera_name: str = "camera", d: list[float] | None = None,
                  distortion_model: str = "plumb_bob") -> None:
        """Write a ROS camera_info YAML file atomically."""
        write_camera_info_yaml(path, self.to_camera_info(d, distortion_model), camera_name)


def _matrix(doc: dict, key: str, rows: int, cols: int | None, path: Path) -> list[float]:
    m = doc.get(key)
    if not isinstance(m, dict) or not isinstance(m.get("data"), list):
        raise UserError(f"{path}: '{key}' must be a mapping with a 'data' list")
    data = m["data"]
    if cols is not None and len(data) != rows * cols:
        raise UserError(f"{path}: '{key}' must hold {rows * cols} values, got {len(data)}")
    return [_finite(f"{key} entry", x) for x in data]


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


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Replace `path` with `data` so a crash leaves either the old or the new file, never a partial one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    # fsync the folder so the rename itself survives a power loss.
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))

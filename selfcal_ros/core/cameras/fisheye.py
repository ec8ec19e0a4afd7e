"""FisheyeCamera: a UCM / EUCM / Double Sphere camera as plain data, the fisheye sibling of PinholeCamera.

Holds the native parameters at one image size and converts to and from the `equidistant` (Kannala-Brandt)
CameraInfo that ROS publishes for fisheye cameras: to_camera_info() fits K, D to this model over its valid field of
view, from_camera_info() fits this model to a nominal equidistant CameraInfo. `fit_rms_px` reports the residual.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import torch

from selfcal_ros.core.cameras.base import Camera
from selfcal_ros.core.cameras.fisheye_models import FISHEYE_MODELS, FisheyeModel, ray_angle
from selfcal_ros.core.cameras.fisheye_fit import fit_equidistant, fit_from_equidistant, valid_rays
from selfcal_ros.errors import UserError

EQUIDISTANT = "equidistant"
YAML_KEY = "selfcal_fisheye"      # the native-parameter block in a calibration YAML
DEFAULT_FOV_DEG = 190.0     # a typical surround-view parking lens
# Native defaults per model (normalised: focal length per image width; cx, cy at the centre): a 190 degree lens
# whose image circle just spans the image width. Shape values are in the ranges published calibrations show
# (Usenko et al. 2018, table of fitted lenses).
DEFAULT_SHAPE = {"ucm": {"alpha": 0.65}, "eucm": {"alpha": 0.62, "beta": 1.05}, "ds": {"xi": -0.2, "alpha": 0.6}}


def get_fisheye_model(name: str) -> FisheyeModel:
    if name not in FISHEYE_MODELS:
        raise UserError(f"unknown fisheye camera model {name!r} (known: {', '.join(sorted(FISHEYE_MODELS))})")
    return FISHEYE_MODELS[name]()


@dataclass(frozen=True)
class FisheyeCamera(Camera):
    """Native fisheye intrinsics at (width, height).

    params: in `FISHEYE_MODELS[model].param_names` order (fx, fy, cx, cy, shape...); fov_deg: the lens' field of
    view (full angle): pixels whose ray is further than fov_deg / 2 from the axis are outside the image circle."""

    model: str
    width: int
    height: int
    params: tuple[float, ...]
    fov_deg: float = DEFAULT_FOV_DEG
    fit_rms_px: float | None = field(default=None, compare=False)   # residual of the fit that produced it

    def __post_init__(self) -> None:
        m = get_fisheye_model(self.model)
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not float(v).is_integer() or int(v) <= 0:
                raise UserError(f"camera {name} must be a positive integer, got {v!r}")
            object.__setattr__(self, name, int(v))
        if len(self.params) != len(m.param_names):
            raise UserError(f"{self.model} needs {len(m.param_names)} parameters {m.param_names}, "
                            f"got {len(self.params)}")
        vals = tuple(float(v) for v in self.params)
        if not all(math.isfinite(v) for v in vals) or vals[0] <= 0 or vals[1] <= 0:
            raise UserError(f"invalid {self.model} parameters {vals}: must be finite with fx, fy > 0")
        object.__setattr__(self, "params", vals)
        for name, v in zip(m.param_names[4:], vals[4:]):
            lo, hi = m.shape_domain.get(name, (-float("inf"), float("inf")))
            if not lo < v < hi:
                raise UserError(f"{self.model} {name} must be in ({lo:g}, {hi:g}), got {v:g}")
        if not 0 < float(self.fov_deg) <= 360:
            raise UserError(f"field of view must be in (0, 360] degrees, got {self.fov_deg}")

    # -- accessors, so code written for PinholeCamera keeps working ------------------------------------------
    fx = property(lambda self: self.params[0])
    fy = property(lambda self: self.params[1])
    cx = property(lambda self: self.params[2])
    cy = property(lambda self: self.params[3])

    @property
    def camera_model(self) -> FisheyeModel:
        return get_fisheye_model(self.model)

    @property
    def model_name(self) -> str:
        return self.model

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] of the native model (not a pinhole K)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def as_dict(self) -> dict[str, float]:
        """{"fx", "fy", "cx", "cy", <shape names>...}."""
        return dict(zip(self.camera_model.param_names, self.params))

    def tensor(self, dtype: torch.dtype = torch.float64) -> torch.Tensor:
        """(1, P) parameters for the CameraModel functions."""
        return torch.tensor([self.params], dtype=dtype)

    @classmethod
    def from_dict(cls, model: str, width: int, height: int, values: dict[str, Any],
                  fov_deg: float = DEFAULT_FOV_DEG) -> FisheyeCamera:
        names = get_fisheye_model(model).param_names
        missing = [n for n in names if n not in values]
        if missing:
            raise UserError(f"{model} camera is missing {missing}")
        return cls(model, width, height, tuple(float(values[n]) for n in names), fov_deg)

    def with_values(self, values: dict[str, float]) -> FisheyeCamera:
        """The same camera with the given parameters replaced (the others kept)."""
        return FisheyeCamera.from_dict(self.model, self.width, self.height, {**self.as_dict(), **values},
                                       self.fov_deg)

    def shape_distance_px(self, other: FisheyeCamera) -> float:
        """See shape_distance_px (module function)."""
        return shape_distance_px(self, other)

    @classmethod
    def default(cls, model: str, width: int, height: int, fov_deg: float = DEFAULT_FOV_DEG,
                **overrides: float) -> FisheyeCamera:
        """A typical lens: fov_deg across the image width, principal point at the centre; overrides by name."""
        m = get_fisheye_model(model)
        shape = {**DEFAULT_SHAPE[model], **{k: v for k, v in overrides.items() if k in m.shape_names}}
        unit = cls(model, width, height, (1.0, 1.0, 0.0, 0.0, *(shape[n] for n in m.shape_names)), fov_deg)
        # Radius of the fov/2 ray for f = 1; scale f so that ray lands on the image's left/right edge.
        half = math.radians(min(fov_deg, 359.0) / 2)
        ray = torch.tensor([[[math.sin(half)], [0.0], [math.cos(half)]]], dtype=torch.float64)
        r1 = float(m.project(ray, unit.tensor())[0][0, 0, 0])
        f = (width / 2) / r1
        values = {"fx": f, "fy": f, "cx": (width - 1) / 2, "cy": (height - 1) / 2, **shape}
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls.from_dict(model, width, height, values, fov_deg)

    def scaled(self, width: int, height: int) -> FisheyeCamera:
        """The same camera for the image resized to (width, height) (shape parameters unchanged)."""
        sx, sy = width / self.width, height / self.height
        p = self.camera_model.scale_params(self.tensor(), sx, sy)[0].tolist()
        return FisheyeCamera(self.model, width, height, tuple(p), self.fov_deg)

    # -- the image: valid region and rays ----------------------------------------------------------------------
    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit rays of every pixel centre and the valid mask: (rays (3, H, W) float64, valid (H, W) bool).

        Valid: inside the model's image domain, re-projectable, and within fov_deg / 2 of the optical axis."""
        m, p = self.camera_model, self.tensor()
        v, u = torch.meshgrid(torch.arange(self.height, dtype=torch.float64),
                              torch.arange(self.width, dtype=torch.float64), indexing="ij")
        pix = torch.stack([u.reshape(-1), v.reshape(-1)])[None]
        rays = m.unproject(pix, p)
        valid = m.unproject_valid(pix, p) & m.project(rays, p)[1]
        valid = valid & (ray_angle(rays) <= math.radians(self.fov_deg) / 2)
        return (rays[0].reshape(3, self.height, self.width).numpy(),
                valid[0, 0].reshape(self.height, self.width).numpy())

    # -- CameraInfo ----------------------------------------------------------------------------------------
    def equidistant(self, step: float | None = None) -> tuple[np.ndarray, np.ndarray, float]:
        """Kannala-Brandt fit over the valid field of view: (K (3, 3), D (4,), RMS residual px).

        Cached per camera (the node publishes, persists and reports the same camera: one fit, not three)."""
        step = step or max(2.0, max(self.width, self.height) / 64)
        K, D, rms = _equidistant_cached(self.model, self.width, self.height, self.params, self.fov_deg, float(step))
        return K.copy(), D.copy(), rms

    def to_camera_info(self, frame_id: str = "", d: list[float] | None = None, distortion_model: str = "",
                       step: float | None = None) -> dict:
        """CameraInfo plain data, distortion_model "equidistant", K and D = (k1..k4) fitted to this model (d and
        distortion_model are a pinhole's, ignored)."""
        return self.camera_info_and_residual(frame_id, step=step)[0]

    def camera_info_and_residual(self, frame_id: str = "", d: list[float] | None = None,
                                 distortion_model: str = "", step: float | None = None) -> tuple[dict, float]:
        """(equidistant CameraInfo plain data, RMS residual px of its fit over the valid field of view); d and
        distortion_model are a pinhole's and ignored here: the D is the fit's."""
        K, D, rms = self.equidistant(step)
        info = {"width": self.width, "height": self.height, "distortion_model": EQUIDISTANT,
                "d": [float(x) for x in D], "k": [float(x) for x in K.ravel()],
                "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                "p": [float(x) for x in (K[0, 0], 0.0, K[0, 2], 0.0, 0.0, K[1, 1], K[1, 2], 0.0, 0.0, 0.0, 1.0, 0.0)],
                "frame_id": frame_id}
        return info, rms

    @classmethod
    def from_camera_info(cls, fields: dict, model: str, fov_deg: float = DEFAULT_FOV_DEG,
                         step: float | None = None) -> FisheyeCamera:
        """Fit `model` to an equidistant CameraInfo (plain data) over the image's valid field of view."""
        dm = str(fields.get("distortion_model") or "")
        if dm != EQUIDISTANT:
            raise UserError(f"cannot start a {model} camera from a {dm or 'missing'!r} camera_info: "
                            f"expected distortion_model 'equidistant'")
        try:
            width, height = int(fields["width"]), int(fields["height"])
            K = np.asarray([float(x) for x in fields["k"]], np.float64).reshape(3, 3)
            D = [float(x) for x in fields.get("d") or []]
        except (KeyError, TypeError, ValueError) as e:
            raise UserError(f"equidistant camera_info has missing or invalid fields: {e}") from None
        if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or not all(map(math.isfinite, D)):
            raise UserError("equidistant camera_info has a non-finite or non-positive K / D")
        step = step or max(2.0, max(width, height) / 64)
        p, rms = fit_from_equidistant(get_fisheye_model(model), K, D, width, height, step, fov_deg)
        return cls(model, width, height, tuple(p.tolist()), fov_deg, fit_rms_px=rms)

    # -- calibration YAML --------------------------------------------------------------------------------------
    def save_yaml(self, path: str | Path, camera_name: str = "camera", d: list[float] | None = None,
                  distortion_model: str = "") -> float:
        """Write a ROS camera_info YAML (equidistant K, D: what camera_info_manager / image_proc read) with the
        native parameters in an extra `selfcal_fisheye` block (ignored by ROS tools); atomic. -> fit RMS px.
        d, distortion_model: ignored (a pinhole's)."""
        import yaml

        from selfcal_ros.core.files import atomic_write_text

        info, rms = self.camera_info_and_residual()
        doc = {"image_width": self.width, "image_height": self.height, "camera_name": camera_name,
               "camera_matrix": {"rows": 3, "cols": 3, "data": info["k"]},
               "distortion_model": EQUIDISTANT,
               "distortion_coefficients": {"rows": 1, "cols": 4, "data": info["d"]},
               "rectification_matrix": {"rows": 3, "cols": 3, "data": info["r"]},
               "projection_matrix": {"rows": 3, "cols": 4, "data": info["p"]},
               YAML_KEY: {"model": self.model, "params": self.as_dict(), "fov_deg": self.fov_deg,
                          "equidistant_fit_rms_px": float(rms)}}
        atomic_write_text(path, yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))
        return rms

    @classmethod
    def load_yaml(cls, path: str | Path, model: str, fov_deg: float = DEFAULT_FOV_DEG) -> FisheyeCamera:
        """Read a camera_info YAML: the native `selfcal_fisheye` block when it holds `model`, otherwise fit
        `model` to the file's equidistant K, D (UserError for other distortion models or corrupt files)."""
        import yaml

        from selfcal_ros.core.cameras.calib_file import read_camera_info_yaml

        info = read_camera_info_yaml(path)                  # validates the standard part
        block = (yaml.safe_load(Path(path).read_text()) or {}).get(YAML_KEY)
        if isinstance(block, dict) and block.get("model") == model and isinstance(block.get("params"), dict):
            try:
                return cls.from_dict(model, info["width"], info["height"], block["params"],
                                     float(block.get("fov_deg", fov_deg)))
            except (TypeError, ValueError) as e:
                raise UserError(f"{path}: invalid {YAML_KEY} block: {e}") from None
        return cls.from_camera_info(info, model, fov_deg)


@lru_cache(maxsize=32)
def _equidistant_cached(model: str, width: int, height: int, params: tuple[float, ...], fov_deg: float,
                        step: float) -> tuple[np.ndarray, np.ndarray, float]:
    p = torch.tensor(params, dtype=torch.float64)
    return fit_equidistant(get_fisheye_model(model), p, width, height, step, fov_deg)


def shape_distance_px(a: FisheyeCamera, b: FisheyeCamera, step: float | None = None) -> float:
    """Largest pixel distance over a's valid field of view between the projections of the same rays with a's and
    with b's shape parameters, both at a's fx, fy, cx, cy (b scaled to a's size): what the shape change alone does
    to the image. Why pixels: shape parameters trade against each other (DS xi against alpha), so their own values
    can wander while the image they describe stays put."""
    if a.model != b.model:
        raise UserError(f"cannot compare a {a.model} camera with a {b.model} one")
    b = b.scaled(a.width, a.height) if (b.width, b.height) != (a.width, a.height) else b
    step = step or max(2.0, max(a.width, a.height) / 32)
    pix, rays = _valid_rays_cached(a.model, a.width, a.height, a.params, a.fov_deg, float(step))
    mixed = torch.tensor([a.params[:4] + b.params[4:]], dtype=torch.float64)
    moved = a.camera_model.project(rays[None], mixed)[0][0]
    return float((moved - pix).norm(dim=0).max()) if pix.shape[1] else 0.0


@lru_cache(maxsize=16)
def _valid_rays_cached(model: str, width: int, height: int, params: tuple[float, ...], fov_deg: float,
                       step: float) -> tuple[torch.Tensor, torch.Tensor]:
    return valid_rays(get_fisheye_model(model), torch.tensor(params, dtype=torch.float64), width, height, step, fov_deg)


def lens_mask_from_max(lit: np.ndarray | torch.Tensor, threshold: float = 8.0) -> torch.Tensor:
    """The image circle from a per-pixel maximum brightness (H, W) in 0-255 over frames -> (H, W) bool: the largest
    4-connected region brighter than `threshold`, eroded by 1 px (rim pixels blended with the black drop out)."""
    import cv2

    m = lit.detach().cpu().numpy() if isinstance(lit, torch.Tensor) else np.asarray(lit)
    on = (m > threshold).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(on, connectivity=4)
    if n > 1:                                          # keep the largest lit region: the circle itself
        on = (labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))).astype(np.uint8)
    on = cv2.erode(on, np.ones((3, 3), np.uint8))
    return torch.from_numpy(on > 0)


def lens_mask_from_images(images: np.ndarray | torch.Tensor, threshold: float = 8.0) -> torch.Tensor:
    """The image circle measured from frames: (N, H, W, 3) uint8 RGB -> (H, W) bool, True where any frame is
    brighter than `threshold` (0-255) in any channel, then eroded by 1 px so rim pixels blended with the black drop out.

    A fisheye's black surround is fixed in the image whatever the intrinsics estimate says, so measuring it beats
    deriving it from a nominal that may be a few % off."""
    imgs = images.detach().cpu().numpy() if isinstance(images, torch.Tensor) else np.asarray(images)
    return lens_mask_from_max(imgs.max(axis=(0, 3)), threshold)


def is_fisheye(camera_model: str) -> bool:
    return camera_model in FISHEYE_MODELS


__all__ = ["FisheyeCamera", "get_fisheye_model", "is_fisheye", "lens_mask_from_images", "lens_mask_from_max",
           "shape_distance_px", "EQUIDISTANT", "YAML_KEY", "DEFAULT_FOV_DEG", "DEFAULT_SHAPE"]

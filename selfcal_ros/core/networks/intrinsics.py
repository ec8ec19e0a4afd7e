"""IntrinsicNet: camera model + image shape -> K, one sigmoid-bounded parameter per intrinsic (vidar's form).

value = sigmoid(p) * scale + offset; pinhole scales are fx, fy <- H + W, cx <- W, cy <- H (offset 0), so p = 0
gives the image centre and f = (H + W) / 2. A nominal K initialises p = logit((v - offset) / scale).

Fisheye models (ucm, eucm, ds; core/cameras/fisheye_models.py) add their shape parameters with bounds that keep the model valid
(UCM alpha in (0, 0.8), EUCM alpha in (0, 1) and beta in (0.01, 4.01), DS xi in (-1, 1) and alpha in (0, 1)); the
nominal is then a FisheyeCamera (FisheyeCamera.from_camera_info converts an `equidistant` camera_info), and
without one the shape starts at FisheyeCamera's typical lens.
"""
from __future__ import annotations

import math
from collections.abc import Iterable

import torch
import torch.nn as nn

from selfcal_ros.core.cameras.models import get_camera_model
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.cameras.fisheye_models import ray_angle
from selfcal_ros.core.cameras.fisheye import DEFAULT_FOV_DEG, DEFAULT_SHAPE, FisheyeCamera
from selfcal_ros.errors import UserError


LENS_MARGIN = 0.04  # fraction of the half field of view that a derived lens mask stays inside


def _logit(x: float) -> float:
    x = min(max(x, 1e-6), 1 - 1e-6)
    return math.log(x / (1 - x))


class IntrinsicNet(nn.Module):
    """Learnable intrinsics at image size (width, height).

    forward() -> K (3, 3); params() -> (P,) in the camera model's order. aspect_tie makes fy = fx * the nominal
    fy / fx (the raw fy parameter is then unused); `frozen` names parameters that get no gradient.
    """

    def __init__(self, width: int, height: int, camera_model: str = "pinhole",
                 nominal: PinholeCamera | FisheyeCamera | None = None,
                 aspect_tie: bool = False, frozen: Iterable[str] = ()) -> None:
        super().__init__()
        self.width, self.height = int(width), int(height)
        self.model = get_camera_model(camera_model)
        self.camera_model = camera_model
        self.names = self.model.param_names
        self.fisheye = camera_model != "pinhole"
        if nominal is not None and nominal.model_name != camera_model:
            raise UserError(f"a {camera_model} IntrinsicNet needs a {camera_model} nominal camera, got "
                            f"{nominal.model_name}")
        # The lens' field of view (fisheye): where its image circle ends; not learned.
        self.fov_deg = float(nominal.fov_deg if nominal is not None and nominal.fov_deg is not None else DEFAULT_FOV_DEG)
        self._lens: torch.Tensor | None = None
        bounds = self.model.param_bounds(self.width, self.height)
        init = nominal.scaled(self.width, self.height).as_dict() if nominal is not None else None
        if init is None and self.fisheye:
            init_shape = DEFAULT_SHAPE[camera_model]      # a typical lens rather than the middle of the bounds
        else:
            init_shape = {}
        scale, offset, raw = [], [], []
        for name in self.names:
            s, o = bounds[name]
            if init is not None and name in ("fx", "fy"):
                s = max(s, 2.0 * init[name])  # long lenses: keep the nominal focal length inside the sigmoid range
            scale.append(s)
            offset.append(o)
            if init is not None:
                raw.append(_logit((init[name] - o) / s))
            elif name in init_shape:
                raw.append(_logit((init_shape[name] - o) / s))
            else:
                raw.append(0.0)
        self.register_buffer("scale", torch.tensor(scale, dtype=torch.float64))
        self.register_buffer("offset", torch.tensor(offset, dtype=torch.float64))
        aspect = 1.0 if init is None else init["fy"] / init["fx"]
        self.register_buffer("aspect", torch.tensor(aspect, dtype=torch.float64))
        # One Parameter per intrinsic so freezing one is just requires_grad = False.
        self.raw = nn.ParameterDict({n: nn.Parameter(torch.tensor(v, dtype=torch.float32)) for n, v in zip(self.names, raw)})
        self.aspect_tie = False
        self.frozen: frozenset[str] = frozenset()
        self.set_aspect_tie(aspect_tie)
        self.set_frozen(frozen)

    def set_frozen(self, names: Iterable[str]) -> None:
        """Freeze exactly these parameters (the rest are trainable, except fy while the aspect tie holds)."""
        names = frozenset(names)
        unknown = names - set(self.names)
        if unknown:
            raise UserError(f"cannot freeze unknown intrinsics {sorted(unknown)} (have {list(self.names)})")
        self.frozen = names
        for n in self.names:
            self.raw[n].requires_grad_(n not in names and not (self.aspect_tie and n == "fy"))

    def set_aspect_tie(self, tie: bool) -> None:
        """Tie fy = fx * aspect (aspect from the nominal K). Untying keeps the current fy value."""
        if self.aspect_tie and not tie:
            with torch.no_grad():
                values = self.values()
                i = self.names.index("fy")
                p = (values[i].double() - self.offset[i]) / self.scale[i]
                self.raw["fy"].fill_(_logit(float(p)))
        self.aspect_tie = bool(tie)
        self.set_frozen(getattr(self, "frozen", frozenset()))

    def values(self) -> torch.Tensor:
        """(P,) float32 intrinsics in pixels, in `names` order."""
        raw = torch.stack([self.raw[n] for n in self.names])
        v = torch.sigmoid(raw) * self.scale.to(raw.dtype) + self.offset.to(raw.dtype)
        if self.aspect_tie:
            fx = v[self.names.index("fx")]
            v = torch.cat([v[:1], (fx * self.aspect.to(raw.dtype))[None], v[2:]])
        return v

    def params(self) -> torch.Tensor:
        """Alias of values(): (P,) camera-model parameters."""
        return self.values()

    def forward(self) -> torch.Tensor:
        """K (3, 3) at (width, height), differentiable w.r.t. the raw parameters."""
        fx, fy, cx, cy = self.values()[:4]
        zero, one = torch.zeros_like(fx), torch.ones_like(fx)
        return torch.stack([fx, zero, cx, zero, fy, cy, zero, zero, one]).view(3, 3)

    def camera(self) -> PinholeCamera | FisheyeCamera:
        """The current intrinsics at (width, height): a PinholeCamera, or a FisheyeCamera for ucm / eucm / ds."""
        if self.fisheye:
            values = [float(v) for v in self.values().detach().double()]
            # A saturated sigmoid can land exactly on an open bound (float32): step just inside it.
            for i, name in enumerate(self.names[4:], start=4):
                lo, hi = self.model.shape_domain[name]
                values[i] = min(max(values[i], lo + 1e-6), hi - 1e-6)
            return FisheyeCamera(self.camera_model, self.width, self.height, tuple(values), self.fov_deg)
        fx, fy, cx, cy = (float(v) for v in self.values()[:4].detach())
        return PinholeCamera(self.width, self.height, fx, fy, cx, cy)

    def lens_mask(self) -> torch.Tensor | None:
        """(1, 1, H, W) bool: pixels inside the fisheye's image circle; None for pinhole (every pixel).

        The circle is physical: it does not move while the intrinsics are learned (a mask that followed the
        estimate would let the loss shrink it to drop hard pixels). So it is computed once, from the parameters
        at first use (the nominal, or a loaded checkpoint's), LENS_MARGIN inside it, until set_camera() or
        set_lens_mask() replaces it."""
        if not self.fisheye:
            return None
        if self._lens is None:
            p = self.values().detach().double()[None]
            v, u = torch.meshgrid(torch.arange(self.height, dtype=torch.float64),
                                  torch.arange(self.width, dtype=torch.float64), indexing="ij")
            pix = torch.stack([u.reshape(-1), v.reshape(-1)])[None]
            rays = self.model.unproject(pix, p)
            ok = self.model.unproject_valid(pix, p) & self.model.project(rays, p)[1]
            # 4 % inside the model's circle: a nominal a few % off must not let the black border vote.
            ok = ok & (ray_angle(rays) <= math.radians(self.fov_deg) / 2 * (1 - LENS_MARGIN))
            self._lens = ok.reshape(1, 1, self.height, self.width).to(self.scale.device)
        return self._lens

    def set_lens_mask(self, mask: torch.Tensor | None) -> None:
        """Use this (H, W) or (1, 1, H, W) bool image circle (e.g. measured from the images); None: recompute."""
        self._lens = None if mask is None else mask.reshape(1, 1, self.height, self.width).bool()

    def set_camera(self, cam: PinholeCamera | FisheyeCamera) -> None:
        """Set the parameters from a camera (scaled to this net's resolution)."""
        if cam.model_name != self.camera_model:
            raise UserError(f"cannot set a {self.camera_model} IntrinsicNet from a {cam.model_name} camera")
        if self.fisheye:
            self.fov_deg = float(cam.fov_deg)
            self._lens = None
        d = cam.scaled(self.width, self.height).as_dict()
        with torch.no_grad():
            for i, n in enumerate(self.names):
                if n in d:
                    self.raw[n].fill_(_logit((d[n] - float(self.offset[i])) / float(self.scale[i])))

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [self.raw[n] for n in self.names if self.raw[n].requires_grad]

"""IntrinsicNet: camera model + image shape -> K, one sigmoid-bounded parameter per intrinsic (vidar's form).

value = sigmoid(p) * scale + offset; pinhole scales are fx, fy <- H + W, cx <- W, cy <- H (offset 0), so p = 0
gives the image centre and f = (H + W) / 2. A nominal K initialises p = logit((v - offset) / scale).
"""
from __future__ import annotations

import math
from collections.abc import Iterable

import torch
import torch.nn as nn

from selfcal_ros.core.camera import PinholeCamera, get_camera_model
from selfcal_ros.errors import UserError


def _logit(x: float) -> float:
    x = min(max(x, 1e-6), 1 - 1e-6)
    return math.log(x / (1 - x))


class IntrinsicNet(nn.Module):
    """Learnable intrinsics at image size (width, height).

    forward() -> K (3, 3); params() -> (P,) in the camera model's order. aspect_tie makes fy = fx * the nominal
    fy / fx (the raw fy parameter is then unused); `frozen` names parameters that get no gradient.
    """

    def __init__(self, width: int, height: int, camera_model: str = "pinhole", nominal: PinholeCamera | None = None,
                 aspect_tie: bool = False, frozen: Iterable[str] = ()) -> None:
        super().__init__()
        self.width, self.height = int(width), int(height)
        self.model = get_camera_model(camera_model)
        self.camera_model = camera_model
        self.names = self.model.param_names
        bounds = self.model.param_bounds(self.width, self.height)
        init = nominal.scaled(self.width, self.height).as_dict() if nominal is not None else None
        scale, offset, raw = [], [], []
        for name in self.names:
            s, o = bounds[name]
            if init is not None and name in ("fx", "fy"):
                s = max(s, 2.0 * init[name])  # long lenses: keep the nominal focal length inside the sigmoid range
            scale.append(s)
            offset.append(o)
            raw.append(0.0 if init is None else _logit((init[name] - o) / s))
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

    def camera(self) -> PinholeCamera:
        fx, fy, cx, cy = (float(v) for v in self.values()[:4].detach())
        return PinholeCamera(self.width, self.height, fx, fy, cx, cy)

    def set_camera(self, cam: PinholeCamera) -> None:
        """Set the parameters from a camera (scaled to this net's resolution)."""
        d = cam.scaled(self.width, self.height).as_dict()
        with torch.no_grad():
            for i, n in enumerate(self.names):
                if n in d:
                    self.raw[n].fill_(_logit((d[n] - float(self.offset[i])) / float(self.scale[i])))

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [self.raw[n] for n in self.names if self.raw[n].requires_grad]

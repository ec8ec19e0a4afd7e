"""SelfCalModel: depth net + pose net + IntrinsicNet, the self-supervised loss over triplets, checkpoints."""
from __future__ import annotations

import io
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from selfcal_ros.core.cameras.models import get_camera_model
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.files import atomic_write_bytes
from selfcal_ros.core.cameras.fisheye import FisheyeCamera
from selfcal_ros.core.geometry import disp_to_depth, pose_from_axisangle_translation, warp
from selfcal_ros.core.losses import min_reprojection, photometric, smoothness, smoothness_weight
from selfcal_ros.core.networks import DepthDecoder, IntrinsicNet, PoseDecoder, ResnetEncoder
from selfcal_ros.errors import UserError

CHECKPOINT_FORMAT = "selfcal_ros/checkpoint/1"
# Fields that fix the saved weights' meaning; a checkpoint differing in any of them is refused.
ARCHITECTURE_FIELDS = ("encoder_layers", "encoder_width", "width", "height", "camera_model", "scales", "min_depth", "max_depth")
SOURCE_FRAMES = (-1, 1)


@dataclass
class ModelConfig:
    encoder_layers: int = 18
    encoder_width: float = 1.0   # channel multiplier of both encoders (1.0 = torchvision ResNet)
    width: int = 640
    height: int = 192
    camera_model: str = "pinhole"
    learn_intrinsics: bool = True
    aspect_tie: bool = True
    scales: tuple = (0, 1, 2, 3)
    min_depth: float = 0.1
    max_depth: float = 100.0
    automask: bool = True        # Monodepth2 auto-masking (identity loss in the minimum)
    mask_invalid: bool = True    # pixels warped from outside a source image or behind it do not vote

    def __post_init__(self) -> None:
        self.scales = tuple(int(s) for s in self.scales)
        if self.width <= 0 or self.height <= 0:
            raise UserError(f"model resolution must be positive, got {self.width}x{self.height}")
        if not self.scales or any(s not in (0, 1, 2, 3) for s in self.scales) or 0 not in self.scales:
            raise UserError(f"scales must be a subset of (0, 1, 2, 3) containing 0, got {self.scales}")
        get_camera_model(self.camera_model)  # UserError naming the known models (pinhole, ucm, eucm, ds)


class DepthNet(nn.Module):
    """Encoder + decoder: img (B, 3, H, W) -> {("disp", s): (B, 1, H / 2**s, W / 2**s)}."""

    def __init__(self, layers: int, scales: tuple, weights_path: str | None = None, width: float = 1.0) -> None:
        super().__init__()
        self.encoder = ResnetEncoder(layers, 1, weights_path, width)
        self.decoder = DepthDecoder(self.encoder.num_ch_enc, scales)

    def forward(self, img: torch.Tensor) -> dict[tuple[str, int], torch.Tensor]:
        return self.decoder(self.encoder(img))


class PoseNet(nn.Module):
    """Encoder on a stacked pair + decoder: (B, 6, H, W) -> T (B, 4, 4) mapping points of frame 0 into frame 1."""

    def __init__(self, layers: int, weights_path: str | None = None, width: float = 1.0) -> None:
        super().__init__()
        self.encoder = ResnetEncoder(layers, 2, weights_path, width)
        self.decoder = PoseDecoder(self.encoder.num_ch_enc)

    def forward(self, pair: torch.Tensor, invert: bool = False) -> torch.Tensor:
        aa, t = self.decoder(self.encoder(pair))
        return pose_from_axisangle_translation(aa[:, 0], t[:, 0], invert=invert)


class SelfCalModel(nn.Module):
    """Monodepth2 x IntrinsicNet.

    forward(frames (B, 3, 3, H, W) = [prev, cur, next], depth=None, pose=None) -> (losses, outputs):
      losses {"loss", "photometric", "smoothness"} scalars;
      outputs {("disp", s): (B, 1, H/2**s, W/2**s), ("depth", s): (B, 1, H, W), ("pose", f): T_src_tgt (B, 4, 4),
               "K": (B, 3, 3), ("warped", f, s): (B, 3, H, W), ("valid", f, s): (B, 1, H, W) bool,
               "automask": (B, 1, H, W) bool at scale 0} for f in (-1, +1).
    depth= holds the depth fixed (precomputed/frozen, scale 0 only); pose= {-1: T, +1: T} holds T_src_tgt fixed.
    Fisheye camera models (config.camera_model ucm | eucm | ds): depth is the RANGE along the unit ray (what the
    model's unproject pairs with), the warp goes through the model, and pixels outside the lens' image circle
    (IntrinsicNet.lens_mask) neither vote as targets nor are sampled from sources; outputs add "params" (B, P).
    """

    def __init__(self, config: ModelConfig, nominal: PinholeCamera | FisheyeCamera | None = None,
                 encoder_weights: str | None = None) -> None:
        super().__init__()
        self.config = config
        self.extra: dict = {}  # the "extra" dict of the checkpoint this model was loaded from
        self.depth_net = DepthNet(config.encoder_layers, config.scales, encoder_weights, config.encoder_width)
        self.pose_net = PoseNet(config.encoder_layers, encoder_weights, config.encoder_width)
        self.intrinsics = IntrinsicNet(config.width, config.height, config.camera_model, nominal,
                                       aspect_tie=config.aspect_tie)
        if not config.learn_intrinsics:
            self.intrinsics.set_frozen(self.intrinsics.names)

    # -- inference helpers ---------------------------------------------------------------------------------
    def predict_depth(self, img: torch.Tensor) -> torch.Tensor:
        """img (B, 3, H, W) -> z-depth (B, 1, H, W) from the scale-0 disparity."""
        return disp_to_depth(self.depth_net(img)[("disp", 0)], self.config.min_depth, self.config.max_depth)[1]

    def predict_pose(self, src: torch.Tensor, tgt: torch.Tensor, src_is_later: bool = False) -> torch.Tensor:
        """src, tgt (B, 3, H, W) -> T_src_tgt (B, 4, 4).

        Like Monodepth2 the pair is always fed in temporal order, so the net only ever sees forward time:
        src earlier -> net(src, tgt) = T_tgt_src, inverted; src later -> net(tgt, src) = T_src_tgt.
        """
        if src_is_later:
            return self.pose_net(torch.cat([tgt, src], 1))
        return self.pose_net(torch.cat([src, tgt], 1), invert=True)

    def camera(self) -> PinholeCamera | FisheyeCamera:
        """Current intrinsics at (config.width, config.height) (a FisheyeCamera for ucm / eucm / ds)."""
        return self.intrinsics.camera()

    def parameter_groups(self, lr: float, lr_intrinsics: float) -> list[dict]:
        """Adam param groups: {"name": "networks"} at lr and {"name": "intrinsics"} at lr_intrinsics (non-empty only)."""
        nets = [p for m in (self.depth_net, self.pose_net) for p in m.parameters() if p.requires_grad]
        groups = [{"name": "networks", "params": nets, "lr": lr},
                  {"name": "intrinsics", "params": self.intrinsics.trainable_parameters(), "lr": lr_intrinsics}]
        return [g for g in groups if g["params"]]

    # -- loss --------------------------------------------------------------------------------------------
    def forward(self, frames: torch.Tensor, depth: torch.Tensor | None = None,
                pose: dict[int, torch.Tensor] | None = None) -> tuple[dict[str, torch.Tensor], dict[Any, torch.Tensor]]:
        if frames.dim() != 5 or frames.shape[1] != 3 or frames.shape[2] != 3:
            raise ValueError(f"frames must be (B, 3, 3, H, W), got {tuple(frames.shape)}")
        b, _, _, h, w = frames.shape
        cfg = self.config
        tgt = frames[:, 1]
        sources = {-1: frames[:, 0], 1: frames[:, 2]}
        out: dict[Any, torch.Tensor] = {}

        if depth is None:
            if h % 32 or w % 32:  # five stride-2 stages in the encoder, mirrored by the decoder's skips
                raise UserError(f"the depth net needs a resolution that is a multiple of 32, got {w}x{h}")
            disps = self.depth_net(tgt)
            scales = cfg.scales
            for s in scales:
                out[("disp", s)] = disps[("disp", s)]
                # Monodepth2: every scale's disparity is upsampled so the photometric loss runs at full resolution.
                up = F.interpolate(disps[("disp", s)], (h, w), mode="bilinear", align_corners=False)
                out[("depth", s)] = disp_to_depth(up, cfg.min_depth, cfg.max_depth)[1]
        else:
            scales = (0,)
            out[("depth", 0)] = depth.to(frames.dtype).expand(b, 1, h, w)

        for f in SOURCE_FRAMES:
            if pose is not None:
                T = pose[f].to(frames.dtype)
                out[("pose", f)] = T.expand(b, 4, 4) if T.dim() == 2 or T.shape[0] == 1 else T
            else:
                out[("pose", f)] = self.predict_pose(sources[f], tgt, src_is_later=f > 0)

        out["K"] = self.intrinsics().to(frames.dtype).expand(b, 3, 3)
        params = self.intrinsics.values().to(frames.dtype)[None].expand(b, -1)
        out["params"] = params
        lens = self.intrinsics.lens_mask()          # None for pinhole
        if lens is not None:
            lens = lens.to(frames.device)
        identity = [photometric(sources[f], tgt) for f in SOURCE_FRAMES] if cfg.automask else None

        photo_total = frames.new_zeros(())
        smooth_total = frames.new_zeros(())
        for s in scales:
            rep, valid = [], []
            for f in SOURCE_FRAMES:
                warped, ok = warp(sources[f], out[("depth", s)], out[("pose", f)], self.intrinsics.model, params,
                                  src_valid=lens)
                if lens is not None:
                    ok = ok & lens
                out[("warped", f, s)], out[("valid", f, s)] = warped, ok
                rep.append(photometric(warped, tgt))
                valid.append(ok)
            loss_map, automask, weight = min_reprojection(rep, identity, valid if cfg.mask_invalid else None)
            if lens is not None:
                weight = weight * lens.to(weight.dtype)   # the black outside the image circle never votes
            if s == 0:
                out["automask"] = automask
            photo_total = photo_total + (loss_map * weight).sum() / weight.sum().clamp(min=1.0)
            if ("disp", s) in out:
                disp = out[("disp", s)]
                img = tgt if s == 0 else F.interpolate(tgt, disp.shape[-2:], mode="area")
                smooth_total = smooth_total + smoothness_weight(s) * smoothness(disp, img)
        n = len(scales)
        losses = {"loss": (photo_total + smooth_total) / n, "photometric": photo_total / n,
                  "smoothness": smooth_total / n}
        return losses, out

    # -- checkpoints -------------------------------------------------------------------------------------
    def save_checkpoint(self, path: str | Path, extra: dict | None = None, half: bool = False) -> None:
        """Save {"format", "config", "camera", "state_dict", "extra"} atomically; half=True stores the nets in
        fp16 (the intrinsics stay fp32) for a small bundled model."""
        extra = dict(extra or {})
        _check_plain(extra, "extra")
        sd = {}
        for k, v in self.state_dict().items():
            v = v.detach().cpu()
            if half and v.is_floating_point() and not k.startswith("intrinsics."):
                v = v.half()
            sd[k] = v.clone()
        cfg = asdict(self.config)
        cfg["scales"] = list(cfg["scales"])
        cam = self.camera()
        ckpt = {"format": CHECKPOINT_FORMAT, "config": cfg,
                "camera": {"model": self.config.camera_model, "width": cam.width, "height": cam.height,
                           **cam.as_dict(), **({"fov_deg": cam.fov_deg} if cam.fov_deg is not None else {})},
                "state_dict": sd, "extra": extra}
        buf = io.BytesIO()
        torch.save(ckpt, buf)
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load_checkpoint(cls, path: str | Path, expect: ModelConfig | None = None,
                        map_location: str | torch.device = "cpu") -> SelfCalModel:
        """Load a checkpoint (weights_only); UserError when it is not one or its architecture differs from
        `expect`. Non-architecture fields of `expect` (learn_intrinsics, aspect_tie, automask, ...) are applied."""
        ckpt = read_checkpoint(path, map_location)
        try:
            config = ModelConfig(**ckpt["config"])
        except TypeError as e:
            raise UserError(f"{path}: checkpoint config is not understood ({e})") from None
        if expect is not None:
            diff = [f"{k} {getattr(config, k)!r} != {getattr(expect, k)!r}" for k in ARCHITECTURE_FIELDS
                    if getattr(config, k) != getattr(expect, k)]
            if diff:
                raise UserError(f"{path} does not match the requested model: " + ", ".join(diff))
        model = cls(config)
        sd = {k: (v.float() if v.dtype == torch.float16 else v) for k, v in ckpt["state_dict"].items()}
        try:
            model.load_state_dict(sd)
        except RuntimeError as e:
            raise UserError(f"{path}: checkpoint weights do not fit the model ({str(e).splitlines()[0]})") from None
        model.extra = ckpt.get("extra", {})
        fov = (ckpt.get("camera") or {}).get("fov_deg")
        if model.intrinsics.fisheye and isinstance(fov, (int, float)):
            model.intrinsics.fov_deg = float(fov)        # the lens' field of view is not a weight: restore it
        if expect is not None:
            model.config = ModelConfig(**asdict(expect))
            model.intrinsics.set_aspect_tie(expect.aspect_tie)
            model.intrinsics.set_frozen(() if expect.learn_intrinsics else model.intrinsics.names)
        return model.to(map_location)


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """The raw checkpoint dict (weights_only=True), validated: UserError("... is not a selfcal_ros checkpoint")."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"checkpoint not found: {path}")
    try:
        with warnings.catch_warnings():  # torch warns about foreign pickle protocols before refusing them
            warnings.simplefilter("ignore")
            ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - pickles with code, zips of other things, garbage
        raise UserError(f"{path} is not a selfcal_ros checkpoint ({type(e).__name__})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        found = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise UserError(f"{path} is not a selfcal_ros checkpoint (format {found!r}, expected {CHECKPOINT_FORMAT!r})")
    for key in ("config", "state_dict"):
        if not isinstance(ckpt.get(key), dict):
            raise UserError(f"{path} is not a selfcal_ros checkpoint (no '{key}')")
    return ckpt


def _check_plain(value: Any, where: str) -> None:
    """Only types torch.load(weights_only=True) reads back: dict/list/tuple/str/int/float/bool/None/tensor."""
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, (str, int)):
                raise TypeError(f"{where}: key {k!r} must be str or int")
            _check_plain(v, f"{where}.{k}")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_plain(v, f"{where}[{i}]")
    elif not (value is None or isinstance(value, (str, int, float, bool, torch.Tensor))):
        raise TypeError(f"{where}: {type(value).__name__} cannot be stored in a weights_only checkpoint")


__all__ = ["ModelConfig", "SelfCalModel", "DepthNet", "PoseNet", "read_checkpoint", "CHECKPOINT_FORMAT",
           "ARCHITECTURE_FIELDS"]

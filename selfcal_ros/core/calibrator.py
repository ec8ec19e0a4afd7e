"""OnlineCalibrator: frames in -> keyframe triplets -> fine-tuning rounds -> gated estimates of K.

ROS-free and synchronous, so `selfcal replay` and the node drive exactly the same code, and a replay is
deterministic for a seed. What is learned, and what is frozen (why: CPU budget and DESIGN.md's error analysis):
- depth: frozen; each buffered target's depth is computed once (depth net under no_grad, or a given depth_fn)
- pose: the pose encoder is frozen and its features are cached once per keyframe pair; the pose *decoder* is
  fine-tuned (Adam, lr_pose), so pose still adapts to the K being learned at a fraction of the cost
- K: an IntrinsicNet at the net size, initialised from the published K (Adam, lr_intrinsics)
Each round = `steps_per_round` steps over random training triplets; the round's estimate is the mean K of its
second half (Polyak average), the candidate is the median over the last `aggregate_rounds` rounds, and the
ConfidenceGate decides whether it replaces the published K.
"""
from __future__ import annotations

import copy
import math
import threading
from collections import deque
from dataclasses import dataclass, field, fields, replace
from typing import Any, Callable

import cv2
import numpy as np
import torch

from selfcal_ros.core.camera import PinholeCamera
from selfcal_ros.core.gate import PARAM_NAMES, ConfidenceGate, GateConfig, GateDecision, observability
from selfcal_ros.core.geometry import pose_from_axisangle_translation, warp
from selfcal_ros.core.keyframes import Keyframe, KeyframeSelector, Triplet, TripletBuffer, rotation_rates
from selfcal_ros.core.losses import min_reprojection, photometric
from selfcal_ros.core.networks import IntrinsicNet
from selfcal_ros.errors import UserError

DepthFn = Callable[[torch.Tensor], torch.Tensor]  # (B, 3, h, w) in [0, 1] -> (B, 1, h, w) z-depth


@dataclass(frozen=True)
class CalibratorConfig:
    net_width: int = 320
    net_height: int = 96
    steps_per_round: int = 10
    triplets_per_step: int = 4
    buffer_size: int = 64
    lr_intrinsics: float = 1e-2
    lr_pose: float = 1e-4
    min_keyframe_motion_px: float = 1.0
    max_time_gap_s: float = 0.5
    aspect_tie: bool = True
    holdout_every: int = 4
    holdout_triplets: int = 8
    aggregate_rounds: int = 5
    seed: int = 0
    gate: GateConfig = field(default_factory=GateConfig)

    @classmethod
    def from_params(cls, params: dict[str, Any]) -> CalibratorConfig:
        """From the parameter table (`selfcal_ros.params`): unknown keys are ignored."""
        own = {f.name for f in fields(cls)} - {"gate"}
        gate_names = {f.name for f in fields(GateConfig)}
        return cls(**{k: v for k, v in params.items() if k in own},
                   gate=GateConfig(**{k: v for k, v in params.items() if k in gate_names}))


@dataclass(frozen=True)
class Estimate:
    """One round's outcome. Cameras are at the incoming image size."""
    round: int
    stamp: float                        # newest keyframe in the buffer when the round ran
    camera: PinholeCamera               # aggregated candidate (median over recent rounds)
    raw: PinholeCamera                  # this round's own estimate
    loss: float                         # mean training photometric loss of the round
    loss_published: float | None        # A/B on held-out triplets (None when the gate stopped before the test)
    loss_candidate: float | None
    excitation: dict[str, float]        # deg per keyframe step: per parameter, plus "yaw" and "pitch"
    observable: dict[str, bool]
    decision: GateDecision
    published: PinholeCamera            # what is published after this round

    @property
    def accepted(self) -> bool:
        return self.decision.accepted

    @property
    def reason(self) -> str:
        return self.decision.reason

    @property
    def confidence(self) -> float:
        return self.decision.confidence


def to_net_tensor(image: np.ndarray, width: int, height: int) -> tuple[torch.Tensor, np.ndarray]:
    """(H, W, 3) uint8 RGB -> ((3, height, width) float32 [0, 1], (height, width) uint8 grey)."""
    small = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    grey = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)
    return torch.from_numpy(small).permute(2, 0, 1).float().div_(255.0), grey


def identity_loss(frames: torch.Tensor) -> torch.Tensor:
    """frames (B, 3, 3, h, w) -> (B, 2, h, w) photometric error of the unwarped sources (auto-masking)."""
    return torch.cat([photometric(frames[:, 0], frames[:, 1]), photometric(frames[:, 2], frames[:, 1])], 1)


def photometric_loss(frames: torch.Tensor, depth: torch.Tensor, T_prev: torch.Tensor, T_next: torch.Tensor,
                     K: torch.Tensor, identity: torch.Tensor | None = None, reduce: bool = True) -> torch.Tensor:
    """Monodepth2's min-reprojection loss with auto-masking at one scale.

    frames (B, 3, 3, h, w) [prev, cur, next], depth (B, 1, h, w) of cur, T_prev / T_next (B, 4, 4) = T_src_cur,
    K (B, 3, 3), identity (B, 2, h, w) from `identity_loss` (cached by the caller; computed when None)
    -> scalar (reduce) or (B,) per-triplet loss."""
    tgt = frames[:, 1]
    ident = identity if identity is not None else identity_loss(frames)
    ident = [ident[:, 0:1], ident[:, 1:2]]
    rep, valid = [], []
    for src, T in ((frames[:, 0], T_prev), (frames[:, 2], T_next)):
        warped, ok = warp(src, depth, T, K)
        rep.append(photometric(warped, tgt))
        valid.append(ok)
    # noise=0: no global RNG draw, so rounds are deterministic and an A/B compares like with like.
    loss, _, weight = min_reprojection(rep, ident, valid, noise=0.0)
    per = (loss * weight).sum((1, 2, 3)) / weight.sum((1, 2, 3)).clamp(min=1.0)
    return per.mean() if reduce else per


class OnlineCalibrator:
    """add_frame() as frames arrive, run_round() whenever ready(); thread-safe between one producer and one worker.

    model: a SelfCalModel (its depth net and pose net are used; its own IntrinsicNet is not: K starts from
    `nominal` / `start`). depth_fn replaces the depth net (e.g. an onnxruntime runner)."""

    def __init__(self, model: torch.nn.Module, nominal: PinholeCamera, config: CalibratorConfig | None = None,
                 start: PinholeCamera | None = None, device: str | torch.device = "cpu",
                 depth_fn: DepthFn | None = None) -> None:
        cfg = config or CalibratorConfig()
        if cfg.net_width == 0 or cfg.net_height == 0:  # 0: the size the checkpoint was trained at
            mc = model.config
            cfg = replace(cfg, net_width=cfg.net_width or mc.width, net_height=cfg.net_height or mc.height)
        self.config = cfg
        if cfg.net_width % 32 or cfg.net_height % 32:
            raise UserError(f"net_width and net_height must be multiples of 32, got {cfg.net_width}x{cfg.net_height}")
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()  # eval: BatchNorm keeps its statistics on tiny batches
        for p in self.model.parameters():
            p.requires_grad_(False)
        self._depth_fn = depth_fn
        self._decoder0 = copy.deepcopy(model.pose_net.decoder.state_dict())
        self.nominal = nominal
        self.image_size: tuple[int, int] | None = None  # (width, height) of the incoming images
        self.published = start or nominal
        self._lock = threading.RLock()          # buffer and published K (held briefly)
        self._round_lock = threading.Lock()     # a whole round; reset() waits for the running round to end
        self._events: deque[str] = deque(maxlen=100)
        self.selector = KeyframeSelector(cfg.min_keyframe_motion_px)
        self.buffer = TripletBuffer(cfg.buffer_size, cfg.max_time_gap_s, cfg.holdout_every)
        self.gate = ConfidenceGate(cfg.gate, nominal)
        self.frames_seen = 0
        self.keyframes = 0
        self.keyframes_since_round = 0
        self.rounds = 0
        self.steps = 0
        self._last_stamp: float | None = None
        self._last_kf_grey: np.ndarray | None = None
        self._kf_index = 0
        self._reset_learning(self.published)

    # -- state ---------------------------------------------------------------------------------------------
    def _reset_learning(self, start: PinholeCamera) -> None:
        """Fresh IntrinsicNet at `start`, pose decoder back to the checkpoint, new optimiser and RNG."""
        cfg = self.config
        self.model.pose_net.decoder.load_state_dict(self._decoder0)
        self.decoder = self.model.pose_net.decoder
        for p in self.decoder.parameters():
            p.requires_grad_(True)
        self.intrinsics = IntrinsicNet(cfg.net_width, cfg.net_height, "pinhole", start,
                                       aspect_tie=cfg.aspect_tie).to(self.device)
        self.optimizer = torch.optim.Adam([
            {"params": self.intrinsics.trainable_parameters(), "lr": cfg.lr_intrinsics},
            {"params": list(self.decoder.parameters()), "lr": cfg.lr_pose}])
        self.rng = np.random.default_rng(cfg.seed)
        self.round_estimates: deque[PinholeCamera] = deque(maxlen=cfg.aggregate_rounds)
        self.gate.reset()

    def pop_events(self) -> list[str]:
        """One-line notes about the input (size change, time jump, ...) since the last call."""
        with self._lock:
            out = list(self._events)
            self._events.clear()
        return out

    def reset(self, nominal: PinholeCamera | None = None) -> None:
        """Back to the nominal K (optionally a new one): the learning restarts, the buffer is kept."""
        with self._round_lock, self._lock:
            if nominal is not None:
                self.nominal = nominal
            self.gate.nominal = self.nominal
            self.published = self._at_image_size(self.nominal)
            self._reset_learning(self.published)

    def set_nominal(self, nominal: PinholeCamera) -> None:
        """A new nominal for the plausibility bounds only (the published K and the learning are kept)."""
        with self._lock:
            self.nominal = nominal
            self.gate.nominal = nominal

    def set_reference(self, camera: PinholeCamera) -> None:
        """An external calibration becomes the published K, the nominal the bounds refer to, and the start."""
        self.reset(camera)

    def set_option(self, **values: Any) -> None:
        """Change run-time-safe options (steps_per_round, lr_*, gate thresholds, ...) without losing state."""
        with self._lock:
            gate_names = {f.name for f in fields(GateConfig)}
            cfg_vals = {k: v for k, v in values.items() if k in {f.name for f in fields(CalibratorConfig)} - {"gate"}}
            gate_vals = {k: v for k, v in values.items() if k in gate_names}
            gate = GateConfig(**{**self.config.gate.__dict__, **gate_vals})
            self.config = CalibratorConfig(**{**{f.name: getattr(self.config, f.name) for f in fields(CalibratorConfig)},
                                              **cfg_vals, "gate": gate})
            self.gate.config = gate
            self.selector.min_motion_px = self.config.min_keyframe_motion_px
            self.buffer.capacity, self.buffer.max_gap_s = self.config.buffer_size, self.config.max_time_gap_s
            self.optimizer.param_groups[0]["lr"] = self.config.lr_intrinsics
            self.optimizer.param_groups[1]["lr"] = self.config.lr_pose

    def _at_image_size(self, cam: PinholeCamera) -> PinholeCamera:
        if self.image_size is None or (cam.width, cam.height) == self.image_size:
            return cam
        return cam.scaled(*self.image_size)

    # -- input ---------------------------------------------------------------------------------------------
    def add_frame(self, stamp: float, image: np.ndarray, depth: np.ndarray | None = None,
                  T_world_cam: np.ndarray | None = None) -> bool:
        """image (H, W, 3) uint8 RGB at stamp (s) -> True if kept as a keyframe.

        depth (H, W) z-depth and T_world_cam (4, 4) are optional known values (a depth sensor, ground truth in
        tests): when given they replace the depth net / the pose net for triplets around this frame."""
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise UserError(f"expected an (H, W, 3) uint8 RGB image, got {image.dtype} {image.shape}")
        cfg = self.config
        h, w = image.shape[:2]
        with self._lock:
            self.frames_seen += 1
            if self.image_size != (w, h):
                if self.image_size is not None:
                    self._events.append(f"image size changed {self.image_size[0]}x{self.image_size[1]} -> {w}x{h}: "
                                        "K rescaled, buffer reset")
                    self.buffer.clear()
                    self.selector.reset()
                self.image_size = (w, h)
                self.published = self._at_image_size(self.published)
                self.gate.reset()
            if self._last_stamp is not None and stamp < self._last_stamp:
                self._events.append(f"timestamp went backwards ({self._last_stamp:.3f} -> {stamp:.3f} s): "
                                    "buffer reset")
                self.buffer.clear()
                self.selector.reset()
            elif self._last_stamp is not None and stamp == self._last_stamp:
                return False  # a repeated message
            self._last_stamp = stamp
        tensor, grey = to_net_tensor(image, cfg.net_width, cfg.net_height)
        with self._lock:
            keep, _motion = self.selector.offer(grey)
            if not keep:
                return False
            kf = Keyframe(self._kf_index, stamp, tensor.to(self.device))
            self._kf_index += 1
            prev = self._last_kf_grey
            self._last_kf_grey = grey
            K_net = self.published.scaled(cfg.net_width, cfg.net_height).K
        if prev is not None and prev.shape == grey.shape:
            kf.geo_rot = rotation_rates(prev, grey, K_net)
        with self._lock:
            if depth is not None:
                d = cv2.resize(depth.astype(np.float32), (cfg.net_width, cfg.net_height), interpolation=cv2.INTER_NEAREST)
                kf.depth = torch.from_numpy(d)[None].to(self.device)
            if T_world_cam is not None:
                kf.pose = np.asarray(T_world_cam, dtype=np.float64)
            self.buffer.push(kf)
            self.keyframes += 1
            self.keyframes_since_round += 1
            return True

    def ready(self) -> bool:
        """Enough triplets for a round: at least 2 for training and 1 held out for the A/B test."""
        with self._lock:
            return len(self.buffer.train()) >= 2 and len(self.buffer.held_out(1)) >= 1

    # -- per-triplet caches (computed once) -------------------------------------------------------------------
    @torch.no_grad()
    def _fill_caches(self, triplets: list[Triplet]) -> None:
        """Frozen target depth and frozen pose-encoder features of both pairs, once per triplet."""
        todo = [t for t in triplets if t.depth is None]
        if not todo:
            return
        cur = torch.stack([t.frames[1].image for t in todo])
        known = [t.frames[1].depth for t in todo]
        if any(k is None for k in known):
            depth = self._depth_fn(cur) if self._depth_fn is not None else self.model.predict_depth(cur)
        ident = identity_loss(torch.stack([torch.stack([f.image for f in t.frames]) for t in todo]))
        for i, t in enumerate(todo):
            t.depth = known[i] if known[i] is not None else depth[i]
            t.cache["identity"] = ident[i]
        # Pose encoder on the temporally ordered pairs (prev, cur) and (cur, next); the decoder reads the last map.
        pairs = torch.cat([torch.stack([torch.cat([t.frames[0].image, t.frames[1].image]) for t in todo]),
                           torch.stack([torch.cat([t.frames[1].image, t.frames[2].image]) for t in todo])])
        feats = self.model.pose_net.encoder(pairs)[-1]
        n = len(todo)
        for i, t in enumerate(todo):
            t.cache["feat"] = (feats[i], feats[n + i])
            poses = [f.pose for f in t.frames]
            if all(p is not None for p in poses):
                # T_src_cur = inv(T_world_src) @ T_world_cur
                t.cache["T"] = tuple(torch.from_numpy(np.linalg.inv(poses[j]) @ poses[1]).float().to(self.device)
                                     for j in (0, 2))

    def _poses(self, batch: list[Triplet]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> T_prev_cur (B, 4, 4), T_next_cur (B, 4, 4), axis-angle of both pairs (B, 2, 3) in temporal order."""
        f0 = torch.stack([t.cache["feat"][0] for t in batch])
        f1 = torch.stack([t.cache["feat"][1] for t in batch])
        aa, tr = self.decoder([torch.cat([f0, f1])])
        aa, tr = aa[:, 0], tr[:, 0]
        n = len(batch)
        # The net maps the earlier frame into the later one: (prev, cur) -> T_cur_prev (invert), (cur, next) -> T_next_cur.
        T_prev = pose_from_axisangle_translation(aa[:n], tr[:n], invert=True)
        T_next = pose_from_axisangle_translation(aa[n:], tr[n:])
        fixed = [i for i, t in enumerate(batch) if "T" in t.cache]
        if fixed:
            T_prev, T_next = T_prev.clone(), T_next.clone()
            for i in fixed:
                T_prev[i], T_next[i] = batch[i].cache["T"]
        rot = torch.stack([aa[:n], aa[n:]], 1)
        for i in fixed:  # excitation from the known motion
            rot[i] = torch.stack([_rotvec(batch[i].cache["T"][0].inverse()), _rotvec(batch[i].cache["T"][1])])
        return T_prev, T_next, rot

    @staticmethod
    def _stack(batch: list[Triplet]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> frames (B, 3, 3, h, w), depth (B, 1, h, w), identity loss (B, 2, h, w)."""
        frames = torch.stack([torch.stack([f.image for f in t.frames]) for t in batch])
        return (frames, torch.stack([t.depth for t in batch]),
                torch.stack([t.cache["identity"] for t in batch]))

    # -- learning --------------------------------------------------------------------------------------------
    def _net_camera(self, cam: PinholeCamera) -> torch.Tensor:
        return torch.from_numpy(cam.scaled(self.config.net_width, self.config.net_height).K).float().to(self.device)

    @torch.no_grad()
    def held_out_loss(self, camera: PinholeCamera, held: list[Triplet] | None = None) -> float:
        """Photometric loss of `camera` (any size) on held-out triplets, with the frozen depth and current poses."""
        held = held if held is not None else self.buffer.held_out(self.config.holdout_triplets)
        if not held:
            return float("nan")
        self._fill_caches(held)
        frames, depth, ident = self._stack(held)
        T_prev, T_next, _ = self._poses(held)
        K = self._net_camera(camera).expand(len(held), 3, 3)
        return float(photometric_loss(frames, depth, T_prev, T_next, K, ident))

    def run_round(self) -> Estimate:
        """steps_per_round fine-tuning steps, then the gate. Raises RuntimeError when not ready()."""
        with self._round_lock:
            return self._run_round()

    def _run_round(self) -> Estimate:
        cfg = self.config
        with self._lock:
            if not self.ready():
                raise RuntimeError("run_round() called before ready()")
            train = self.buffer.train()
            held = self.buffer.held_out(cfg.holdout_triplets)
            stamp = self.buffer.triplets[-1].frames[2].stamp
            self.keyframes_since_round = 0
        self._fill_caches(train + held)
        losses, values, rots = [], [], []
        for step in range(cfg.steps_per_round):
            idx = self.rng.choice(len(train), size=cfg.triplets_per_step, replace=len(train) < cfg.triplets_per_step)
            batch = [train[i] for i in idx]
            frames, depth, ident = self._stack(batch)
            T_prev, T_next, rot = self._poses(batch)
            K = self.intrinsics().expand(len(batch), 3, 3)
            loss = photometric_loss(frames, depth, T_prev, T_next, K, ident)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            self.steps += 1
            losses.append(float(loss.detach()))
            rots.append(rot.detach().abs().reshape(-1, 3).mean(0))
            if step >= cfg.steps_per_round // 2:
                values.append(self.intrinsics.values().detach().double().cpu().numpy())
        fx, fy, cx, cy = np.mean(values, axis=0)[:4]
        raw = PinholeCamera(cfg.net_width, cfg.net_height, fx, fy, cx, cy)
        self.round_estimates.append(raw)
        med = {n: float(np.median([getattr(c, n) for c in self.round_estimates])) for n in PARAM_NAMES}
        net_candidate = PinholeCamera(cfg.net_width, cfg.net_height, **med)
        # axis-angle components: x = pitch (y down, z forward), y = yaw.
        rate = torch.stack(rots).mean(0) * 180.0 / math.pi
        rates = {"yaw": float(rate[1]), "pitch": float(rate[0])}
        # Cross-check with image geometry where measured: a parameter counts as excited only when both agree.
        geo = [f.geo_rot for t in train for f in t.frames[1:] if f.geo_rot is not None and "T" not in t.cache]
        if geo:
            g = np.mean(np.array(geo), axis=0)
            rates = {"yaw": min(rates["yaw"], float(g[1])), "pitch": min(rates["pitch"], float(g[0])),
                     "yaw_net": rates["yaw"], "pitch_net": rates["pitch"],
                     "yaw_geometry": float(g[1]), "pitch_geometry": float(g[0])}
        obs = observability(rates, cfg.gate.min_excitation_deg, cfg.aspect_tie)
        rot = math.hypot(rates["yaw"], rates["pitch"])
        excitation = {"fx": rates["yaw"], "fy": max(rates["pitch"], rates["yaw"]) if cfg.aspect_tie else rates["pitch"],
                      "cx": rot, "cy": rot, **rates}
        with self._lock:
            published = self.published
            size = self.image_size
            candidate = net_candidate.scaled(*size)
            decision = self.gate.decide(candidate, published, rates, lambda cam: self.held_out_loss(cam, held))
            if decision.accepted:
                self.published = decision.camera
            self.rounds += 1
            return Estimate(self.rounds, stamp, candidate, raw.scaled(*size), float(np.mean(losses)),
                            decision.loss_published, decision.loss_candidate, excitation, obs, decision,
                            self.published)


def _rotvec(T: torch.Tensor) -> torch.Tensor:
    """(4, 4) -> (3,) axis-angle of its rotation."""
    from selfcal_ros.core.geometry import matrix_to_axis_angle

    return matrix_to_axis_angle(T[None, :3, :3])[0]


def resolve_device(name: str) -> torch.device:
    """"auto" -> cuda when available, else cpu; "cuda" without a GPU is a UserError."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("device 'cuda' requested but torch sees no CUDA device (use device:=auto or cpu)")
    return torch.device(name)


@dataclass
class LoadedModel:
    model: torch.nn.Module
    device: torch.device
    depth_fn: DepthFn | None
    path: str


def load_model(params: dict[str, Any]) -> LoadedModel:
    """The checkpoint named by params["model_path"] (empty: the bundled default) on params["device"], and the
    onnxruntime depth runner when depth_backend is onnx. UserError when missing or invalid."""
    from pathlib import Path

    from selfcal_ros.core.model import SelfCalModel

    path = params.get("model_path") or ""
    if not path:
        from selfcal_ros.train import default_model_path

        path = str(default_model_path())
        if not Path(path).is_file():
            raise UserError(f"the bundled default model is missing ({path}); pass model_path")
    device = resolve_device(params.get("device", "auto"))
    if params.get("threads"):
        torch.set_num_threads(int(params["threads"]))  # process-wide: the node / replay process only
    model = SelfCalModel.load_checkpoint(path, map_location=device)
    depth_fn = None
    if params.get("depth_backend") == "onnx":
        from selfcal_ros.export import OnnxDepth

        onnx_path = params.get("onnx_depth_path") or str(Path(path).with_name("depth.onnx"))
        depth_fn = OnnxDepth(onnx_path)
    return LoadedModel(model, device, depth_fn, path)


def calibrator_from_params(params: dict[str, Any], nominal: PinholeCamera, start: PinholeCamera | None = None,
                           loaded: LoadedModel | None = None) -> OnlineCalibrator:
    """The calibrator that the node and `selfcal replay` both run, configured from the parameter table."""
    loaded = loaded or load_model(params)
    return OnlineCalibrator(loaded.model, nominal, CalibratorConfig.from_params(params), start=start,
                            device=loaded.device, depth_fn=loaded.depth_fn)

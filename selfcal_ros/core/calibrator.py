"""OnlineCalibrator: frames in -> keyframes -> estimation rounds -> gated estimates of K.

ROS-free and synchronous, so `selfcal replay` and the node drive exactly the same code, and a replay is
deterministic for a seed. What is learned, and what is frozen (why: CPU budget and docs/DESIGN.md's error analysis):
- depth: frozen; each buffered target's depth is computed once (depth net under no_grad, or a given depth_fn)
- pose: the pose encoder is frozen and its features are cached once per keyframe pair; the pose *decoder* is
  fine-tuned (Adam, lr_pose) by the learned path; the photometric estimator with pose_refine (its default) fits
  free per-triplet poses instead and leaves the decoder as it is
- K: an IntrinsicNet at the net size, initialised from the published K at every reset (Adam, lr_intrinsics)
With the estimator "window" (the pinhole default) a round is one GTSAM solve of the tracks kept across the keyframe
window (core/calib/), its evidence is per parameter, and its A/B is a cross-validated reprojection cost on held-out
keyframes; then (learn_online) `learn_steps` gradient steps of the IntrinsicNet and the pose decoder on the
buffered triplets: the photometric loss plus the tracked corners' reprojection and a weak pull toward the bundle's
rotations (core/calib/learned.py). The learned K is a second estimate: when it contradicts the geometric move, the
round holds (HoldReason.DISAGREEMENT); the published K is otherwise the gate's decision over the geometric one.
Each round of the estimator "photometric" = `steps_per_round` steps over random training triplets; the round's
estimate is the mean K of its second half (Polyak average). With the estimator "bundle" (the fisheye default) a
round is `steps_per_round` Levenberg-Marquardt iterations of a sparse bundle adjustment over all training triplets
(core/bundle.py: tracked corners, free poses and corner depths, the frozen depth as prior, K shared); for both the
candidate is the median over the last `aggregate_rounds` rounds and the gate's A/B is photometric, on held-out
triplets.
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

from selfcal_ros.core.bundle import Tracks, bundle_adjust, track_triplet
from selfcal_ros.core.camera import CameraModel, PinholeCamera, get_camera_model
from selfcal_ros.core.fisheye_camera import FisheyeCamera, lens_mask_from_max
from selfcal_ros.core.fisheye_pose import pnp_pose_model, rotation_rates_model
from selfcal_ros.core.calib.learned import (LearnedEstimate, bundle_rotations, corner_reprojection, disagreement,
                                            learned_sigma, triplet_corners)
from selfcal_ros.core.calib.state import CalibrationState
from selfcal_ros.core.calib.window_estimator import NoEvidence, WindowEstimator
from selfcal_ros.core.distortion import NO_LENS, DistortedPinhole, LensDistortion
from selfcal_ros.core.gate import PARAM_NAMES, ConfidenceGate, GateConfig, GateDecision, HoldReason, observability
from selfcal_ros.core.geometry import pixel_grid, pose_from_axisangle_translation, warp, warp_model
from selfcal_ros.core.keyframes import (Keyframe, KeyframeSelector, Triplet, TripletBuffer, frame_problem,
                                        rotation_rates)
from selfcal_ros.core.losses import min_reprojection, photometric
from selfcal_ros.core.networks import IntrinsicNet
from selfcal_ros.core.pose_init import pnp_pose
from selfcal_ros.errors import UserError

DepthFn = Callable[[torch.Tensor], torch.Tensor]  # (B, 3, h, w) in [0, 1] -> (B, 1, h, w) z-depth
# A pinhole K, or a fisheye camera (ucm / eucm / ds) with its native parameters; both at one image size.
Camera = PinholeCamera | FisheyeCamera


@dataclass(frozen=True)
class CalibratorConfig:
    net_width: int = 320
    net_height: int = 96
    camera_model: str = "pinhole"       # pinhole | ucm | eucm | ds (a fisheye: range depth, image-circle mask)
    # Fisheye shape parameters learn at lr_intrinsics x this. Why: fx and the shape trade against each other (DS:
    # the axial focal length is fx / (1 + xi)), so at one rate the first steps split a focal error between them
    # and then crawl back along that flat valley (measured, true depth and pose, DS 256x192: fx 3.3 % off after
    # 132 steps at 1x, 0.8 % at 0.1x). The shape is a property of the lens design, the nominal's is usually close.
    lr_shape_scale: float = 0.1
    # window: GTSAM bundle adjustment of tracks kept across the keyframe window (core/calib/, pinhole only);
    # bundle: three-view bundle adjustment per triplet (core/bundle.py; the fisheye path until the window takes a
    # Camera); photometric: the IntrinsicNet on the photometric loss; auto: window for pinhole, bundle for fisheye.
    estimator: str = "auto"
    window_keyframes: int = 64          # window estimator: keyframes in the sliding window
    min_window_rotation_deg: float = 5.0   # window estimator: rotation range about an axis before it observes K
    max_sigma_px: float = 4.0           # window estimator: largest (inflated) 1-sigma, image px, of a cx / cy that may change
    # Bundle estimator, fisheye: also learn the shape parameters (else they keep the published values). Why off:
    # fx and the shape trade (DS: axial focal fx / (1 + xi)); measured, DS 640x480, 38 triplets, 10 % nominal:
    # 1-sigma of fx 2.4 % with the shape free (fx +3.6 %, true depth) against 0.34 % held (fx -0.4 %, learned depth).
    ba_shape: bool = False
    # Window estimator, pinhole: also estimate the lens' k1, k2 (the rest of D held); the gate treats them like a
    # fisheye's shape, by the pixels they move the image rim. Off: the nominal D is held.
    refine_distortion: bool = False
    track_max_width: int = 1280         # corners are tracked at the image size, downscaled to at most this width
    ba_prior_weight: float = 0.01       # (log z - log z_depth_net)^2 against a squared pixel, per corner
    ba_huber_px: float = 1.0            # robust threshold of the reprojection error, tracking pixels
    steps_per_round: int = 10
    triplets_per_step: int = 4
    buffer_size: int = 64
    lr_intrinsics: float = 1e-2
    lr_pose: float = 1e-4
    pose_refine: bool = True
    lr_pose_refine: float = 1e-4
    ab_pose_steps: int = 20
    min_principal_point_fov_deg: float = 40.0
    min_keyframe_motion_px: float = 1.0
    max_time_gap_s: float = 0.5
    aspect_tie: bool = True
    holdout_every: int = 4
    holdout_triplets: int = 8
    aggregate_rounds: int = 5
    # The learned path (window estimator): after each geometric round, learn_steps gradient steps of the
    # IntrinsicNet and the pose decoder on the buffered triplets (core/calib/learned.py).
    learn_online: bool = True
    learn_steps: int = 4                # gradient steps per round (CPU: ~0.15 s each at 320x96, 4 triplets)
    corner_weight: float = 0.1          # the tracked corners' Huber reprojection error (net px) in the loss
    pose_pull_weight: float = 0.01      # Huber (0.5 deg) gap between the pose net's and the bundle's rotations
    # The learned focal's relative 1-sigma is at least this: its measured error (bench/results/learned.json).
    learned_sigma_floor: float = 0.05
    max_disagreement_sigmas: float = 3.0   # learned and geometric focal further apart than this (combined): hold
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
    """One round's outcome. Cameras are at the incoming image size (PinholeCamera, or FisheyeCamera for a fisheye)."""
    round: int
    stamp: float                        # newest keyframe in the buffer when the round ran
    camera: Camera                      # aggregated candidate (median over recent rounds)
    raw: Camera                         # this round's own estimate
    loss: float                         # mean training photometric loss of the round
    loss_published: float | None        # A/B on held-out triplets (None when the gate stopped before the test)
    loss_candidate: float | None
    excitation: dict[str, float]        # deg per keyframe step: per parameter, plus "yaw" and "pitch"
    observable: dict[str, bool]
    decision: GateDecision
    published: Camera                   # what is published after this round
    learned: LearnedEstimate | None = None   # the learned path's K after this round (window estimator)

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


def resize_nearest(depth: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) -> (height, width): the source pixel nearest each target pixel's centre (no blending across depth
    edges). Why not cv2.INTER_NEAREST: it takes floor(i * scale), up to a source pixel up-left of the centre, and
    that shift biased K (measured, true depth and pose, DS 640x480 -> 256x192: fx +1.34 % / cy -0.49 px, with
    centre sampling +0.72 % / +0.03 px)."""
    H, W = depth.shape[:2]
    xs = np.clip(np.round((np.arange(width) + 0.5) * W / width - 0.5), 0, W - 1).astype(np.intp)
    ys = np.clip(np.round((np.arange(height) + 0.5) * H / height - 0.5), 0, H - 1).astype(np.intp)
    return np.ascontiguousarray(depth[ys][:, xs])


def identity_loss(frames: torch.Tensor) -> torch.Tensor:
    """frames (B, 3, 3, h, w) -> (B, 2, h, w) photometric error of the unwarped sources (auto-masking)."""
    return torch.cat([photometric(frames[:, 0], frames[:, 1]), photometric(frames[:, 2], frames[:, 1])], 1)


def photometric_loss(frames: torch.Tensor, depth: torch.Tensor, T_prev: torch.Tensor, T_next: torch.Tensor,
                     K: torch.Tensor, identity: torch.Tensor | None = None, reduce: bool = True,
                     model: CameraModel | None = None, lens: torch.Tensor | None = None) -> torch.Tensor:
    """Monodepth2's min-reprojection loss with auto-masking at one scale.

    frames (B, 3, 3, h, w) [prev, cur, next], depth (B, 1, h, w) of cur, T_prev / T_next (B, 4, 4) = T_src_cur,
    K (B, 3, 3), identity (B, 2, h, w) from `identity_loss` (cached by the caller; computed when None)
    -> scalar (reduce) or (B,) per-triplet loss.
    With `model` (a fisheye CameraModel) K is that model's parameters (B, P), depth is the range along the ray,
    and lens (1, 1, h, w) bool is the image circle: samples must land inside the source's circle, and only
    target pixels inside it (and inside the model's image domain) count."""
    tgt = frames[:, 1]
    ident = identity if identity is not None else identity_loss(frames)
    ident = [ident[:, 0:1], ident[:, 1:2]]
    inside = None
    if model is not None:
        b, _, h, w = tgt.shape
        pix = pixel_grid(h, w, K.dtype, K.device).expand(b, 2, h * w)
        inside = model.unproject_valid(pix, K.detach()).reshape(b, 1, h, w)
        inside = inside & lens if lens is not None else inside
    rep, valid = [], []
    for src, T in ((frames[:, 0], T_prev), (frames[:, 2], T_next)):
        if model is None:
            warped, ok = warp(src, depth, T, K)
        else:
            warped, ok = warp_model(src, depth, T, model, K, src_valid=lens)
            ok = ok & inside
        rep.append(photometric(warped, tgt))
        valid.append(ok)
    # noise=0: no global RNG draw, so rounds are deterministic and an A/B compares like with like.
    loss, _, weight = min_reprojection(rep, ident, valid, noise=0.0)
    if inside is not None:
        weight = weight * inside.to(weight.dtype)   # the black outside the image circle never votes
    per = (loss * weight).sum((1, 2, 3)) / weight.sum((1, 2, 3)).clamp(min=1.0)
    return per.mean() if reduce else per


def check_distortion(distortion: LensDistortion | None, estimator: str, refine: bool = False) -> None:
    """UserError (one line) when `estimator` (window, bundle, photometric; auto = window for a pinhole) cannot
    hold this lens (an estimator that ignored it would learn a K biased by the lens), or refine it."""
    if refine and estimator not in ("window", "auto"):
        raise UserError(f"refine_distortion needs estimator window or auto (estimator is {estimator})")
    if distortion is None:
        return
    if refine and distortion.model != "plumb_bob":
        raise UserError(f"refine_distortion estimates plumb_bob's k1, k2; this camera_info's D is {distortion.model} "
                        "(a rational lens can be held: set refine_distortion false)")
    if estimator not in ("window", "auto"):
        raise UserError(f"camera_info has {distortion.model} distortion D, which only estimator window models "
                        f"(estimator is {estimator}); use estimator auto or window")


class OnlineCalibrator:
    """add_frame() as frames arrive, run_round() whenever ready(); thread-safe between one producer and one worker.

    model: a SelfCalModel (its depth net and pose net are used; its own IntrinsicNet is not: K starts from
    `nominal` / `start`). depth_fn replaces the depth net (e.g. an onnxruntime runner)."""

    def __init__(self, model: torch.nn.Module, nominal: Camera, config: CalibratorConfig | None = None,
                 start: Camera | None = None, device: str | torch.device = "cpu",
                 depth_fn: DepthFn | None = None, distortion: LensDistortion | None = None) -> None:
        """distortion: the nominal's lens (CameraInfo D), held; the window estimator only."""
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
        # Fisheye: the model warps, depth is the range, and the image circle is measured from the keyframes
        # (running maximum brightness at the net size: fixed in the image, unlike a circle derived from a K estimate).
        self.camera_model: CameraModel = get_camera_model(cfg.camera_model)
        self.fisheye = cfg.camera_model != "pinhole"
        self._lit: torch.Tensor | None = None       # (h, w) max over keyframes of the brightest channel, [0, 1]
        self._lit_count = 0
        self._lens: tuple[int, torch.Tensor] | None = None
        for cam in (nominal, start):
            self._check_camera(cam)
        self.estimator = (("bundle" if self.fisheye else "window") if cfg.estimator == "auto" else cfg.estimator)
        if self.estimator not in ("window", "bundle", "photometric"):
            raise UserError(f"estimator must be auto, window, bundle or photometric, got {cfg.estimator!r}")
        if self.estimator == "window" and self.fisheye:
            raise UserError("estimator window is pinhole-only for now; use auto or bundle for a fisheye camera_model")
        if cfg.refine_distortion and self.fisheye:
            raise UserError("refine_distortion is for camera_model pinhole (a fisheye's shape: ba_shape)")
        self.window = WindowEstimator(window=cfg.window_keyframes, holdout_every=cfg.holdout_every,
                                      min_rotation_deg=cfg.min_window_rotation_deg,
                                      max_sigma_focal=cfg.gate.max_uncertainty, max_sigma_px=cfg.max_sigma_px,
                                      aspect_tie=cfg.aspect_tie, refine_distortion=cfg.refine_distortion)
        check_distortion(distortion, self.estimator, cfg.refine_distortion)
        self.window.set_lens(distortion)
        self.state = CalibrationState(self._lensed(nominal), self._lensed(start))
        self._lock = threading.RLock()          # buffer and published K (held briefly)
        self._round_lock = threading.Lock()     # a whole round; reset() waits for the running round to end
        self._events: deque[str] = deque(maxlen=100)
        self.selector = KeyframeSelector(cfg.min_keyframe_motion_px)
        self.buffer = TripletBuffer(cfg.buffer_size, cfg.max_time_gap_s, cfg.holdout_every)
        self.gate = ConfidenceGate(cfg.gate, self.state)
        self.frames_seen = 0
        self.keyframes = 0
        self.keyframes_since_round = 0
        self.rounds = 0
        self.steps = 0
        self.net_steps = 0                      # gradient steps of the nets (the learned path)
        self._last_stamp: float | None = None
        self._last_kf_grey: np.ndarray | None = None
        self._kf_index = 0
        self._reset_learning(self.published)

    # -- state ---------------------------------------------------------------------------------------------
    @property
    def nominal(self) -> Camera:
        return self.state.nominal

    @property
    def published(self) -> Camera:
        """The last accepted K at the image size (read-only: the state's transitions change it)."""
        return self.state.published

    @property
    def image_size(self) -> tuple[int, int] | None:
        """(width, height) of the incoming images, None before the first."""
        return self.state.image_size

    def _check_camera(self, cam: Camera | None) -> None:
        """UserError unless `cam` is of the configured camera model (None passes)."""
        got = "pinhole" if isinstance(cam, PinholeCamera) else getattr(cam, "model", None)
        if cam is not None and got != self.config.camera_model:
            raise UserError(f"camera_model {self.config.camera_model} needs a {self.config.camera_model} camera, got "
                            f"{got}" + (" (convert an equidistant camera_info with fisheye_camera.camera_from_info)"
                                        if self.fisheye else ""))

    @property
    def param_names(self) -> tuple[str, ...]:
        """fx, fy, cx, cy, then the fisheye model's shape parameters (or a refined lens' k1, k2)."""
        return tuple(self.nominal.as_dict()) if self.config.refine_distortion else self.camera_model.param_names

    def _lensed(self, cam: Camera | None) -> Camera | None:
        """With refine_distortion, a pinhole camera carries its lens: its own when it has one, else the held D
        (a zero D without one). Unchanged otherwise."""
        if cam is None or not self.config.refine_distortion or isinstance(cam, DistortedPinhole):
            return cam
        return DistortedPinhole.of(cam, self.window.distortion or NO_LENS)

    def _reset_learning(self, start: Camera) -> None:
        """Fresh IntrinsicNet at `start`, pose decoder back to the checkpoint, new optimiser and RNG."""
        cfg = self.config
        self.model.pose_net.decoder.load_state_dict(self._decoder0)
        self.decoder = self.model.pose_net.decoder
        for p in self.decoder.parameters():
            p.requires_grad_(True)
        self.intrinsics = IntrinsicNet(cfg.net_width, cfg.net_height, cfg.camera_model,
                                       start.pinhole if isinstance(start, PinholeCamera) else start,
                                       aspect_tie=cfg.aspect_tie).to(self.device)
        # The principal-point hold is for the photometric estimator (free poses absorb a shift there); the bundle
        # adjustment learns cy from a 29 deg tall image (measured, 8 seeds: median |cy| error 0.9 px from 2.7 px).
        self.held_axes = (narrow_axes(start, cfg.min_principal_point_fov_deg)
                          if self.estimator == "photometric" and not self.fisheye else ())
        self._ba_camera = start.scaled(cfg.net_width, cfg.net_height)   # float64 warm start of the bundle rounds
        self.window.restart_from(start)          # the window keeps its tracks, and restarts K from here
        if self.held_axes:
            self.intrinsics.set_frozen(self.held_axes)
        shape = [self.intrinsics.raw[n] for n in self.intrinsics.names[len(PARAM_NAMES):]]
        self.optimizer = torch.optim.Adam([
            {"params": [p for p in self.intrinsics.trainable_parameters() if all(p is not q for q in shape)],
             "lr": cfg.lr_intrinsics},
            {"params": list(self.decoder.parameters()), "lr": cfg.lr_pose}]
            + ([{"params": shape, "lr": cfg.lr_intrinsics * cfg.lr_shape_scale}] if shape else []))
        self.rng = np.random.default_rng(cfg.seed)
        self.round_estimates: deque[Camera] = deque(maxlen=cfg.aggregate_rounds)
        self._learned_history: list[dict[str, float]] = []   # the learned fx .. cy after each recent round (image px)
        self._learned_steps = 0
        self.gate.reset()

    def pop_events(self) -> list[str]:
        """One-line notes about the input (size change, time jump, ...) since the last call."""
        with self._lock:
            out = list(self._events)
            self._events.clear()
        return out

    def reset(self, nominal: Camera | None = None) -> None:
        """Back to the nominal K (optionally a new one): the learning restarts, the buffer is kept."""
        self._restart(self.state.reset, nominal)

    def set_nominal(self, nominal: Camera) -> None:
        """A new nominal for the plausibility bounds only (the published K and the learning are kept)."""
        self._check_camera(nominal)
        with self._lock:
            self.state.set_nominal(self._lensed(nominal))

    def set_distortion(self, distortion: LensDistortion | None) -> None:
        """The lens D the raw images have, held while K is learned (None: an undistorted or rectified image).
        With refine_distortion it is the nominal lens the bounds refer to; the published k1, k2 are kept.
        UserError for a lens the estimator cannot hold (check_distortion)."""
        check_distortion(distortion, self.estimator, self.config.refine_distortion)
        with self._lock:        # not the round lock: the window applies a new lens at its next round
            self.window.set_lens(distortion)
            if self.config.refine_distortion:
                self.state.set_nominal(DistortedPinhole.of(self.nominal.pinhole, distortion or NO_LENS))

    def set_reference(self, camera: Camera) -> None:
        """An external calibration becomes the published K, the nominal the bounds refer to, and the start."""
        self._restart(self.state.set_reference, camera)

    def _restart(self, transition: Callable[[Camera | None], None], camera: Camera | None) -> None:
        """A state transition that changes where learning starts: after the running round, learning restarts."""
        self._check_camera(camera)
        with self._round_lock, self._lock:
            transition(self._lensed(camera))
            self._reset_learning(self.published)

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
            self.window.min_rotation_deg = self.config.min_window_rotation_deg
            self.window.max_sigma_px = self.config.max_sigma_px
            self.window.max_sigma_focal = gate.max_uncertainty
            self.buffer.capacity, self.buffer.max_gap_s = self.config.buffer_size, self.config.max_time_gap_s
            self.optimizer.param_groups[0]["lr"] = self.config.lr_intrinsics
            self.optimizer.param_groups[1]["lr"] = self.config.lr_pose
            if len(self.optimizer.param_groups) > 2:    # a fisheye's shape parameters
                self.optimizer.param_groups[2]["lr"] = self.config.lr_intrinsics * self.config.lr_shape_scale

    # -- input ---------------------------------------------------------------------------------------------
    def add_frame(self, stamp: float, image: np.ndarray, depth: np.ndarray | None = None,
                  T_world_cam: np.ndarray | None = None, content_checked: bool = False) -> bool:
        """image (H, W, 3) uint8 RGB at stamp (s) -> True if kept as a keyframe.

        content_checked: the caller already rejected blank / clipped frames (keyframes.frame_problem), e.g. the node,
        which counts and logs them itself; otherwise they are skipped here with an event.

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
                    self._clear_buffer()
                self._lit = None
                self.state.resize((w, h))
                self.gate.reset()
            if self._last_stamp is not None and stamp < self._last_stamp:
                self._events.append(f"timestamp went backwards ({self._last_stamp:.3f} -> {stamp:.3f} s): "
                                    "buffer reset")
                self._clear_buffer()
            elif self._last_stamp is not None and stamp == self._last_stamp:
                return False  # a repeated message
            self._last_stamp = stamp
        problem = None if content_checked else frame_problem(image)
        if problem is not None:
            with self._lock:
                self._events.append(f"frame at {stamp:.3f} s skipped: {problem}")
            return False
        tensor, grey = to_net_tensor(image, cfg.net_width, cfg.net_height)
        with self._lock:
            keep, _motion = self.selector.offer(grey)
            if not keep:
                return False
            kf = Keyframe(self._kf_index, stamp, tensor.to(self.device),
                          grey=self._track_grey(image) if self.estimator in ("bundle", "window") else None)
            self._kf_index += 1
            prev = self._last_kf_grey
            self._last_kf_grey = grey
            cam_net = self.published.scaled(cfg.net_width, cfg.net_height)
            if self.fisheye:
                lit = tensor.amax(0)
                self._lit = lit if self._lit is None else torch.maximum(self._lit, lit)
                self._lit_count += 1
        # The image-geometry rotation cross-checks the triplet estimators' gate only; the window measures its own.
        if prev is not None and prev.shape == grey.shape and self.estimator != "window":
            if self.fisheye:
                kf.geo_rot = rotation_rates_model(prev, grey, cam_net, self._lens_numpy())
            else:
                kf.geo_rot = rotation_rates(prev, grey, cam_net.K)
        with self._lock:
            if depth is not None:
                d = resize_nearest(depth.astype(np.float32), cfg.net_width, cfg.net_height)
                kf.depth = torch.from_numpy(d)[None].to(self.device)
            if T_world_cam is not None:
                kf.pose = np.asarray(T_world_cam, dtype=np.float64)
            self.buffer.push(kf)
            if self.estimator == "window":
                self.window.push(kf)
            self.keyframes += 1
            self.keyframes_since_round += 1
            return True

    def _clear_buffer(self) -> None:
        """Forget the buffered keyframes (a size change, a time jump): triplets, selector and window tracks."""
        self.buffer.clear()
        self.selector.reset()
        self.window.reset()

    def _track_grey(self, image: np.ndarray) -> np.ndarray:
        """(H, W, 3) RGB -> grey at the tracking size: the image size, downscaled to at most track_max_width."""
        grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        cap = self.config.track_max_width
        h, w = grey.shape
        if cap and w > cap:
            grey = cv2.resize(grey, (cap, max(1, round(h * cap / w))), interpolation=cv2.INTER_AREA)
        return grey

    def ready(self) -> bool:
        """Enough triplets for a round: at least 2 for training and 1 held out for the A/B test."""
        with self._lock:
            return len(self.buffer.train()) >= 2 and len(self.buffer.held_out(1)) >= 1

    # -- per-triplet caches (computed once) -------------------------------------------------------------------
    @torch.no_grad()
    def _fill_caches(self, triplets: list[Triplet]) -> None:
        """Frozen target depth, identity loss and known relative poses, once per triplet (pose-encoder features:
        _pose_features, only where the pose net is used)."""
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
        for t in todo:
            poses = [f.pose for f in t.frames]
            if all(p is not None for p in poses):
                # T_src_cur = inv(T_world_src) @ T_world_cur
                t.cache["T"] = tuple(torch.from_numpy(np.linalg.inv(poses[j]) @ poses[1]).float().to(self.device)
                                     for j in (0, 2))

    @torch.no_grad()
    def _pose_features(self, triplets: list[Triplet]) -> None:
        """Frozen pose-encoder features of both pairs, once per triplet (the bundle estimator never needs them)."""
        todo = [t for t in triplets if "feat" not in t.cache]
        if not todo:
            return
        # Pose encoder on the temporally ordered pairs (prev, cur) and (cur, next); the decoder reads the last map.
        pairs = torch.cat([torch.stack([torch.cat([t.frames[0].image, t.frames[1].image]) for t in todo]),
                           torch.stack([torch.cat([t.frames[1].image, t.frames[2].image]) for t in todo])])
        feats = self.model.pose_net.encoder(pairs)[-1]
        n = len(todo)
        for i, t in enumerate(todo):
            t.cache["feat"] = (feats[i], feats[n + i])

    def _net_motion(self, batch: list[Triplet]) -> tuple[torch.Tensor, torch.Tensor]:
        """-> axis-angle (2B, 3) and translation (2B, 3) from the pose decoder: rows [:B] (prev, cur), [B:] (cur, next)."""
        self._pose_features(batch)
        f0 = torch.stack([t.cache["feat"][0] for t in batch])
        f1 = torch.stack([t.cache["feat"][1] for t in batch])
        aa, tr = self.decoder([torch.cat([f0, f1])])
        return aa[:, 0], tr[:, 0]

    def _initial_motion(self, batch: list[Triplet], camera: Camera) -> torch.Tensor:
        """(B, 2, 6) rows [T_cur_prev, T_next_cur] as (axis-angle, translation): PnP at `camera`'s K where it
        succeeds (see pose_init: the pose net's guess is a poor start), else the pose net. A fisheye's PnP runs on
        its rays (fisheye_pose.pnp_pose_model), with `camera`'s model unprojecting the tracked corners."""
        with torch.no_grad():
            m = _motion_rows(*self._net_motion(batch))
        if self.fisheye:
            cam_net, lens = camera.scaled(self.config.net_width, self.config.net_height), self._lens_numpy()

            def solve(grey_tgt: np.ndarray, grey_src: np.ndarray, depth: np.ndarray):
                return pnp_pose_model(grey_tgt, grey_src, depth, cam_net, lens)
        else:
            K_net = self._net_camera(camera).cpu().numpy().astype(np.float64)

            def solve(grey_tgt: np.ndarray, grey_src: np.ndarray, depth: np.ndarray):
                return pnp_pose(grey_tgt, grey_src, depth, K_net)
        for i, t in enumerate(batch):
            geo = self._pnp_motion(t, solve)
            if geo is not None:
                m[i] = geo.to(m)
        return m

    def _refined_motion(self, batch: list[Triplet]) -> torch.Tensor:
        """(B, 2, 6) free motion parameters of each triplet (test-time pose refinement), created on first use.

        Why: the pose net's rotation error trades directly against fx (image shift ~ fx * yaw), so a biased net
        biases K; free per-triplet poses optimised jointly with the shared K leave K to the image evidence of many
        triplets. Each triplet carries (2, 6) parameters and a tiny Adam of its own (triplets come and go)."""
        new = [t for t in batch if "motion" not in t.cache]
        if new:
            for t, m in zip(new, self._initial_motion(new, self.published)):
                m = m.clone().requires_grad_(True)
                t.cache["motion"] = m
                t.cache["motion_opt"] = torch.optim.Adam([m], lr=self.config.lr_pose_refine)
        return torch.stack([t.cache["motion"] for t in batch])

    @staticmethod
    def _pnp_motion(t: Triplet, solve: Callable[[np.ndarray, np.ndarray, np.ndarray], Any]) -> torch.Tensor | None:
        """(2, 6) motion rows [T_cur_prev, T_next_cur] as (axis-angle, translation) from PnP, or None.

        solve(grey_tgt, grey_src, depth_tgt) -> T_src_tgt as (rotation vector, translation), or None."""
        if "grey" not in t.cache:
            t.cache["grey"] = [(f.image.mean(0) * 255.0).round().byte().cpu().numpy() for f in t.frames]
        grey = t.cache["grey"]
        depth = t.depth[0].detach().cpu().numpy()
        prev = solve(grey[1], grey[0], depth)   # T_prev_cur
        nxt = solve(grey[1], grey[2], depth)    # T_next_cur
        if prev is None or nxt is None:
            return None
        R_prev = cv2.Rodrigues(prev[0])[0]
        row0 = np.concatenate([-prev[0], -R_prev.T @ prev[1]])  # inverse: T_cur_prev
        row1 = np.concatenate([nxt[0], nxt[1]])
        return torch.from_numpy(np.stack([row0, row1])).float()

    def _poses(self, batch: list[Triplet], motion: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> T_prev_cur (B, 4, 4), T_next_cur (B, 4, 4), axis-angle of both pairs (B, 2, 3) in temporal order.

        motion (B, 2, 6): explicit motion rows; default the refined ones (pose_refine) or the pose net's."""
        if motion is None and self.config.pose_refine:
            motion = self._refined_motion(batch)
        if motion is None:
            aa, tr = self._net_motion(batch)
        else:
            aa = torch.cat([motion[:, 0, :3], motion[:, 1, :3]])
            tr = torch.cat([motion[:, 0, 3:], motion[:, 1, 3:]])
        n = len(batch)
        # Row 0 maps the earlier frame into the later one, (prev, cur) -> T_cur_prev: invert; row 1 is T_next_cur.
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
    def _net_camera(self, cam: Camera) -> torch.Tensor:
        return torch.from_numpy(cam.scaled(self.config.net_width, self.config.net_height).K).float().to(self.device)

    def _net_tensor(self, cam: Camera, n: int) -> torch.Tensor:
        """What photometric_loss takes for `cam` at the net size: K (n, 3, 3), or a fisheye's parameters (n, P)."""
        if not self.fisheye:
            return self._net_camera(cam).expand(n, 3, 3)
        p = cam.scaled(self.config.net_width, self.config.net_height).tensor(torch.float32)
        return p.to(self.device).expand(n, -1)

    def _learned(self, n: int) -> torch.Tensor:
        """The IntrinsicNet's current camera as photometric_loss takes it (differentiable): (n, 3, 3) or (n, P)."""
        return self.intrinsics().expand(n, 3, 3) if not self.fisheye else self.intrinsics.values()[None].expand(n, -1)

    def _lens_mask(self) -> torch.Tensor | None:
        """(1, 1, h, w) bool image circle at the net size from the keyframes so far (fisheye); None for pinhole."""
        if not self.fisheye:
            return None
        cfg = self.config
        with self._lock:
            lit, count = self._lit, self._lit_count
        if self._lens is None or self._lens[0] != count:
            mask = (lens_mask_from_max(lit * 255.0) if lit is not None
                    else torch.ones(cfg.net_height, cfg.net_width, dtype=torch.bool))
            self._lens = (count, mask.reshape(1, 1, cfg.net_height, cfg.net_width).to(self.device))
        return self._lens[1]

    def _lens_numpy(self) -> np.ndarray | None:
        lens = self._lens_mask()
        return None if lens is None else lens[0, 0].cpu().numpy()

    def _loss_kw(self) -> dict[str, Any]:
        """photometric_loss's camera-model arguments: none for pinhole; the model and the image circle for a fisheye."""
        return {"model": self.camera_model, "lens": self._lens_mask()} if self.fisheye else {}

    def _camera(self, values: dict[str, float], width: int, height: int) -> Camera:
        """A camera of the configured model from parameter values (a fisheye's shape kept inside its open domain)."""
        if not self.fisheye:
            return PinholeCamera(width, height, **{n: values[n] for n in PARAM_NAMES})
        v = dict(values)
        for n in self.camera_model.shape_names:
            lo, hi = self.camera_model.shape_domain[n]
            v[n] = min(max(v[n], lo + 1e-6), hi - 1e-6)
        return FisheyeCamera.from_dict(self.config.camera_model, width, height, v, self.intrinsics.fov_deg)

    def held_out_loss(self, camera: Camera, held: list[Triplet] | None = None) -> float:
        """Photometric loss of `camera` (any size) on held-out triplets, with the frozen depth.

        The poses are first fitted to *this* camera, so that a K is judged with the poses that suit it and the A/B
        cannot favour the K that the training poses were co-tuned with: with the bundle estimator by ab_pose_steps LM
        iterations on the tracked corners (K fixed); with pose_refine by a PnP start at its K and ab_pose_steps of
        photometric pose-only refinement."""
        cfg = self.config
        held = held if held is not None else self.buffer.held_out(cfg.holdout_triplets)
        if not held:
            return float("nan")
        self._fill_caches(held)
        if self.estimator == "bundle":
            loss = self._held_out_bundle_loss(camera, held)
            if loss is not None:
                return loss
        frames, depth, ident = self._stack(held)
        K = self._net_tensor(camera, len(held))
        kw = self._loss_kw()
        motion = None
        if cfg.pose_refine:
            motion = self._initial_motion(held, camera).requires_grad_(True)
            opt = torch.optim.Adam([motion], lr=cfg.lr_pose_refine)
            free = any("T" not in t.cache for t in held)     # known poses (sensor, ground truth) are not refitted
            for _ in range(cfg.ab_pose_steps if free else 0):
                T_prev, T_next, _ = self._poses(held, motion)
                loss = photometric_loss(frames, depth, T_prev, T_next, K, ident, **kw)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
        with torch.no_grad():
            T_prev, T_next, _ = self._poses(held, None if motion is None else motion.detach())
            return float(photometric_loss(frames, depth, T_prev, T_next, K, ident, **kw))

    def _snapshot(self) -> dict[str, Any]:
        """The learning state a diverged round rolls back to (K, pose decoder, optimiser)."""
        return copy.deepcopy({"intrinsics": self.intrinsics.state_dict(), "decoder": self.decoder.state_dict(),
                              "optimizer": self.optimizer.state_dict()})

    def _diverged(self, snapshot: dict[str, Any], step: int, batch: list[Triplet], stamp: float) -> Estimate:
        """A non-finite loss: restore the state from before the round, forget the batch's poses, hold."""
        self.intrinsics.load_state_dict(snapshot["intrinsics"])
        self.decoder.load_state_dict(snapshot["decoder"])
        self.optimizer.load_state_dict(snapshot["optimizer"])
        for t in batch:
            t.cache.pop("motion", None)
            t.cache.pop("motion_opt", None)
        with self._lock:
            # A target whose depth itself is not finite (a failing depth backend) would diverge every round.
            self.buffer.discard([t for t in batch if not bool(torch.isfinite(t.depth).all())])
        return self._hold(f"hold: diverged (non-finite loss or gradient at step {step + 1} of the round); learning "
                          f"state rolled back, {_fmt_cam(self.published)} kept", stamp, event=True,
                          code=HoldReason.DIVERGED)

    def _hold(self, reason: str, stamp: float, event: bool = False, code: HoldReason = HoldReason.NO_EVIDENCE,
              learned: LearnedEstimate | None = None) -> Estimate:
        """A round that produced no estimate: the published K stays, with the reason (and the learned path's K)."""
        with self._lock:
            self.rounds += 1
            published = self.published
            if event:
                self._events.append(reason)
            none = {n: False for n in self.param_names}
            decision = GateDecision(False, reason, 0.0, published, published, none, code=code)
            return Estimate(self.rounds, stamp, published, published, float("nan"), None, None, {}, none,
                            decision, published, learned)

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
        if self.estimator == "window":
            return self._window_round(stamp)
        self._fill_caches(train + held)
        if self.estimator == "bundle":
            fit = self._bundle_round(train)
            if fit is None:
                return self._hold(f"hold: fewer than 2 training triplets with enough tracked corners for the bundle "
                                  f"adjustment; {_fmt_cam(self.published)} kept", stamp)
        else:
            fit = self._photometric_round(train, stamp)
            if isinstance(fit, Estimate):
                return fit
        raw, loss, rates, uncertainty = fit
        return self._gate_round(raw, loss, rates, uncertainty, train, held, stamp)

    def _window_round(self, stamp: float) -> Estimate:
        """Track the new keyframes, solve the GTSAM window, gate on its evidence (geometric A/B on held-out
        keyframes, per-parameter observability from the window's rotation and marginal sigma)."""
        cfg = self.config
        with self._lock:
            published, size = self.published, self.image_size
        depth_fn = self._depth_fn if self._depth_fn is not None else self.model.predict_depth
        free = tuple(n for n in PARAM_NAMES if n not in self.held_axes)
        ev = self.window.run_round(published, depth_fn, free)
        self.steps += cfg.steps_per_round
        # The nets adapt to the camera's own video whether or not this window observes K (a straight road too).
        learned = self._learn_round(stamp, size) if cfg.learn_online else None
        if isinstance(learned, Estimate):
            return learned
        if isinstance(ev, NoEvidence):
            return self._hold(f"hold: {ev.reason}; {_fmt_cam(published)} kept", stamp,
                              code=HoldReason.DIVERGED if ev.diverged else HoldReason.NO_EVIDENCE, learned=learned)
        # A solve that ran off (implausible focal) is no warm start for the next round.
        if abs(ev.candidate.fx / self.nominal.scaled(*size).fx - 1) > cfg.gate.max_deviation:
            self.window.restart_from(published)
        rates = {"yaw": ev.excitation["yaw_rate"], "pitch": ev.excitation["pitch_rate"]}
        decision = self.gate.decide(ev.candidate, published, rates, self.window.held_out_cost,
                                    observed=ev.observed, sigma_px=ev.sigma_px, why=ev.why)
        # Both outcomes state what the geometry says K is (move to the candidate / stay): the learned K must not
        # contradict either.
        if decision.code in (HoldReason.ACCEPTED, HoldReason.NO_CHANGE) and learned is not None \
                and math.isfinite(learned.sigma_rel):
            decision = self._cross_check(decision, learned, ev.sigma_px.get("fx", math.inf), published)
        excitation = {**ev.excitation, **{f"sigma_{n}_px": v for n, v in ev.sigma_px.items()},
                      "ms_per_keyframe": ev.ms_per_keyframe, "landmarks": float(ev.result.landmarks)}
        if cfg.refine_distortion:    # px at the image rim: the candidate lens against the published one, and the
            excitation["lens_shift_px"] = published.shape_distance_px(ev.candidate)   # spread over the stable rounds
            excitation["lens_spread_px"] = self.gate.shape_spread_px()
        with self._lock:
            taken = decision.accepted and self.image_size == size
            if taken:
                self.state.accept(decision.camera)
            self.rounds += 1
            if taken and learned is not None:
                self._anchor_learning(decision.camera)
            return Estimate(self.rounds, stamp, ev.candidate, ev.candidate, ev.result.rms_px,
                            decision.loss_published, decision.loss_candidate, excitation, ev.observed, decision,
                            self.published, learned)

    def _anchor_learning(self, camera: Camera) -> None:
        """The learned path restarts its K from a newly published one (and its history, so the next 3 rounds are
        not cross-checked). Why: a gradient-stepped K lags a solver by tens of rounds (bench/results/learned.json),
        and a pose net trained meanwhile against a stale K learns rotations that fit the stale K (rotation and
        focal trade); from the published K, the learned path's drift away from it is what it says."""
        self.intrinsics.set_camera(camera.pinhole.scaled(self.config.net_width, self.config.net_height))
        for p in self.intrinsics.raw.values():
            self.optimizer.state.pop(p, None)
        self._learned_history.clear()

    def _cross_check(self, decision: GateDecision, learned: LearnedEstimate, sigma_fx_px: float,
                     published: Camera) -> GateDecision:
        """An accept (or a no-change hold) stands only while the learned focal lies between the published and the
        geometric focal, within max_disagreement_sigmas combined sigmas (learned.disagreement); otherwise the round
        holds with HoldReason.DISAGREEMENT, both estimates in the reason."""
        cfg = self.config
        proposal = decision.camera
        k = disagreement(learned.camera.fx, learned.sigma_rel, published.fx, proposal.fx, sigma_fx_px / proposal.fx)
        if k <= cfg.max_disagreement_sigmas:
            return decision
        gap = 100 * (learned.camera.fx / proposal.fx - 1)
        return replace(decision, accepted=False, camera=published, code=HoldReason.DISAGREEMENT, changed=(),
                       reason=f"hold: the learned K (fx {learned.camera.fx:.1f}) and the geometric K (fx "
                              f"{proposal.fx:.1f}) disagree: {gap:+.2f} %, {k:.1f} combined sigma beyond the move "
                              f"from the published fx {published.fx:.1f} (max {cfg.max_disagreement_sigmas:g}); "
                              f"{_fmt_cam(published)} kept")

    def _learn_round(self, stamp: float, size: tuple[int, int]) -> LearnedEstimate | Estimate | None:
        """learn_steps gradient steps of the IntrinsicNet and the pose decoder on the training triplets
        (_learned_objective) -> the learned K, the held Estimate of a diverged round (learning state rolled back),
        or None (no triplet to learn on).

        One host sync per round: the losses and the finiteness checks are read once, after the last step."""
        cfg = self.config
        with self._lock:
            train = self.buffer.train()
        if not train:
            return None
        self._fill_caches(train)
        train = self._drop_nonfinite_depth(train)
        if not train:
            return None
        geo = self._geometry(train)
        # K learns only what the window's rotation excites (on a straight road the photometric loss also falls by
        # drifting an unobserved focal: measured, the shared KITTI 78 frames from the true K, fx -8.4 % in 6 rounds);
        # the pose net adapts either way.
        excited = self.window.excited
        self.intrinsics.set_frozen(n for n in PARAM_NAMES if n not in excited or n in self.held_axes)
        snapshot = self._snapshot()
        losses, batch = [], []
        for _ in range(cfg.learn_steps):
            idx = self.rng.choice(len(train), size=cfg.triplets_per_step, replace=len(train) < cfg.triplets_per_step)
            batch = [train[i] for i in idx]
            loss = self._learned_objective(batch, geo)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            losses.append(loss.detach())
        params = torch.stack([p.detach() for p in self.intrinsics.raw.values()])
        checked = torch.cat([torch.stack(losses), params]).cpu()     # the round's one host sync
        if not bool(torch.isfinite(checked).all()):
            return self._diverged(snapshot, cfg.learn_steps - 1, batch, stamp)
        self.net_steps += len(losses)
        self._learned_steps += len(losses)
        now = self.intrinsics.camera().scaled(*size)
        self._learned_history.append(now.as_dict())
        del self._learned_history[:-cfg.aggregate_rounds]
        # The estimate: the median over the recent rounds (one step moves the focal by ~0.5 %, so single rounds wobble)
        camera = PinholeCamera(*size, **{n: float(np.median([v[n] for v in self._learned_history])) for n in PARAM_NAMES})
        sigma, settled = learned_sigma([v["fx"] for v in self._learned_history], cfg.learned_sigma_floor)
        return LearnedEstimate(camera, sigma, settled, self._learned_steps, float(checked[0]),
                               float(checked[len(losses) - 1]))

    def _drop_nonfinite_depth(self, triplets: list[Triplet]) -> list[Triplet]:
        """The triplets whose frozen depth is finite; the others leave the buffer, with an event. Checked once per
        triplet. Why: a NaN depth makes a NaN sampling grid, and grid_sample's backward has crashed the process on
        one (a failing depth backend: a broken ONNX export, fp16 overflow)."""
        new = [t for t in triplets if "depth_ok" not in t.cache]
        if new:                      # one host sync for all the new triplets
            ok = torch.stack([torch.isfinite(t.depth).all() for t in new]).cpu().tolist()
            for t, good in zip(new, ok):
                t.cache["depth_ok"] = good
        bad = [t for t in triplets if not t.cache["depth_ok"]]
        if bad:
            with self._lock:
                self.buffer.discard(bad)
                self._events.append(f"{len(bad)} triplet(s) with a non-finite depth discarded before learning")
        return [t for t in triplets if t.cache["depth_ok"]]

    def _geometry(self, triplets: list[Triplet]) -> dict[int, tuple]:
        """triplet id -> (its corners tracked into both sources or None, the bundle's (2, 3) rotations or None),
        from the window as the last round left it. The rotations only once the window solves the focal: before
        that its poses sit at the published focal, and rotation trades with the focal (flow ~ f x angle), so a
        pull toward them held the learned focal at a 15 % wrong nominal (measured, turns seed 0). A keyframe's
        tracks do not change once tracked, so a triplet's corners are kept until the tracker rejects more tracks."""
        tracker, bundle = self.window.tracker, self.window.bundle
        poses = bundle.poses if bundle is not None and "fx" in self.window.excited else {}
        size = self.window.track_size
        geo: dict[int, tuple] = {}
        for t in triplets:
            kfs = tuple(f.index for f in t.frames)
            kept = t.cache.get("corners")
            if kept is None or kept[0] != len(tracker.rejected):
                kept = (len(tracker.rejected), triplet_corners(tracker, kfs, t.depth, size) if size[0] else None)
                t.cache["corners"] = kept
            corners = kept[1]
            rot = bundle_rotations(poses, kfs)
            geo[t.id] = (corners, None if rot is None else rot.to(self.device))
        return geo

    def _learned_objective(self, batch: list[Triplet], geo: dict[int, tuple]) -> torch.Tensor:
        """The learned path's loss on a batch (differentiable in the IntrinsicNet and the pose decoder): photometric
        (min-reprojection, auto-mask, SSIM + L1; the depth is frozen, so its smoothness term is a constant and left
        out) + corner_weight x the corners' Huber reprojection + pose_pull_weight x the Huber (0.5 deg) rotation gap
        to the bundle."""
        cfg = self.config
        frames, depth, ident = self._stack(batch)
        T_prev, T_next, motion = self._net_poses(batch)     # through the decoder: the pose net learns
        K = self._learned(len(batch))
        loss = photometric_loss(frames, depth, T_prev, T_next, K, ident)
        corner_terms, pull_terms = [], []
        for j, t in enumerate(batch):
            corners, rot = geo[t.id]
            if corners is not None:
                corner_terms += [corner_reprojection(corners[0], T_prev[j], K[0]),
                                 corner_reprojection(corners[1], T_next[j], K[0])]
            if rot is not None:
                # robust: a bundle pose can be off by a degree where the window restarted
                pull_terms.append(torch.nn.functional.huber_loss(torch.rad2deg(motion[j, :, :3]), torch.rad2deg(rot),
                                                                 delta=0.5, reduction="sum"))
        if corner_terms:
            loss = loss + cfg.corner_weight * torch.stack(corner_terms).mean()
        if pull_terms:
            loss = loss + cfg.pose_pull_weight * torch.stack(pull_terms).mean()
        return loss

    @torch.no_grad()
    def learned_loss(self, triplets: list[Triplet] | None = None) -> float:
        """The learned path's objective (_learned_objective) at the nets' current state, over `triplets` (default:
        the buffer's training triplets), without a step: how well the nets fit the buffer."""
        with self._lock:
            triplets = list(triplets if triplets is not None else self.buffer.train())
        if not triplets:
            return float("nan")
        self._fill_caches(triplets)
        return float(self._learned_objective(triplets, self._geometry(triplets)))

    @torch.no_grad()
    def learned_photometric_loss(self, triplets: list[Triplet]) -> float:
        """Monodepth2's photometric loss of the nets as they stand (the IntrinsicNet's K, the pose net's motion) on
        `triplets`, e.g. held-out ones never trained on."""
        self._fill_caches(triplets)
        frames, depth, ident = self._stack(triplets)
        T_prev, T_next, _ = self._net_poses(triplets)
        return float(photometric_loss(frames, depth, T_prev, T_next, self._learned(len(triplets)), ident))

    def _net_poses(self, batch: list[Triplet]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The pose decoder's motion of each triplet -> T_prev_cur (B, 4, 4), T_next_cur (B, 4, 4) and the motion
        rows (B, 2, 6) [T_cur_prev, T_next_cur] as (axis-angle, translation)."""
        motion = _motion_rows(*self._net_motion(batch))
        T_prev, T_next, _ = self._poses(batch, motion)
        return T_prev, T_next, motion

    def _tracked(self, triplets: list[Triplet]) -> list[Triplet]:
        """The triplets with bundle tracks, tracking each once at first use (PnP start at the current estimate)."""
        out = []
        for t in triplets:
            if "tracks" not in t.cache:
                greys = tuple(f.grey for f in t.frames)
                if any(g is None or g.shape != greys[1].shape for g in greys):
                    t.cache["tracks"] = None
                else:
                    h, w = greys[1].shape
                    t.cache["tracks"] = track_triplet(greys, t.depth[0].cpu().numpy(), self._ba_camera.scaled(w, h),
                                                      lens=self._lens_at(w, h))
            if t.cache["tracks"] is not None:
                out.append(t)
        return out

    def _lens_at(self, width: int, height: int) -> np.ndarray | None:
        """A fisheye's image circle (net size, from the keyframes) at another size; None for pinhole."""
        lens = self._lens_numpy()
        if lens is None:
            return None
        return cv2.resize(lens.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST) > 0

    def _bundle_round(self, train: list[Triplet]
                      ) -> tuple[Camera, float, dict[str, float], dict[str, float]] | None:
        """steps_per_round LM iterations over all training triplets' tracks -> (net-size K, photometric loss with
        the adjusted poses, rotation rates deg/keyframe, 1-sigma per parameter relative to fx), or None when fewer
        than 2 triplets could be tracked."""
        cfg = self.config
        used = self._tracked(train)
        if len(used) < 2:
            return None
        h, w = used[0].frames[1].grey.shape
        free = tuple(n for n in PARAM_NAMES if n not in self.held_axes)
        free += self.camera_model.shape_names if self.fisheye and cfg.ba_shape else ()
        fit = bundle_adjust([t.cache["tracks"] for t in used], self._ba_camera.scaled(w, h), free, cfg.aspect_tie,
                            cfg.steps_per_round, cfg.ba_prior_weight, cfg.ba_huber_px)
        self.steps += cfg.steps_per_round
        raw = fit.camera.scaled(cfg.net_width, cfg.net_height)
        nominal_fx = self.nominal.scaled(cfg.net_width, cfg.net_height).fx
        # The next round warm-starts here, unless this one ran off (few or bad tracks): then from the published K.
        plausible = abs(raw.fx / nominal_fx - 1) <= cfg.gate.max_deviation
        self._ba_camera = raw if plausible else self.published.scaled(cfg.net_width, cfg.net_height)
        self.intrinsics.set_camera(raw)
        loss = self._loss_with_tracks(used, raw)
        rates = {"yaw": float(fit.rotation_deg[1]), "pitch": float(fit.rotation_deg[0])}
        return raw, loss, rates, fit.std_relative_to_fx()

    def _held_out_bundle_loss(self, camera: Camera, held: list[Triplet]) -> float | None:
        """The A/B loss with the bundle estimator: each held-out triplet's poses and corner depths are fitted to
        `camera` (ab_pose_steps LM iterations, K fixed), then scored photometrically. None: nothing tracked."""
        used = self._tracked(held)
        if not used:
            return None
        h, w = used[0].frames[1].grey.shape
        fitted = [t.cache["tracks"].copy() for t in used]
        cfg = self.config
        bundle_adjust(fitted, camera.scaled(w, h), (), cfg.aspect_tie, cfg.ab_pose_steps, cfg.ba_prior_weight,
                      cfg.ba_huber_px)
        return self._loss_with_tracks(used, camera, fitted)

    @torch.no_grad()
    def _loss_with_tracks(self, batch: list[Triplet], camera: Camera, tracks: list[Tracks] | None = None,
                          chunk: int = 8) -> float:
        """Mean photometric loss of `camera` on these triplets with bundle-adjusted poses (theirs, or `tracks`), the
        frozen depth warping."""
        tracks = tracks if tracks is not None else [t.cache["tracks"] for t in batch]
        total = 0.0
        for i in range(0, len(batch), chunk):
            part = batch[i:i + chunk]
            frames, depth, ident = self._stack(part)
            T = torch.zeros(len(part), 2, 4, 4)
            for j, tr in enumerate(tracks[i:i + chunk]):
                T[j, :, :3, :3] = torch.from_numpy(tr.R)
                # The adjusted depths may drift in scale from the frozen depth the warp uses (the prior is weak):
                # the translation is brought to the frozen depth's scale at the corners.
                scale = float(np.exp(np.median(tr.log_depth0 - tr.log_depth)))
                T[j, :, :3, 3] = torch.from_numpy(tr.t * scale)
                T[j, :, 3, 3] = 1.0
            T = T.to(self.device)
            per = photometric_loss(frames, depth, T[:, 0], T[:, 1], self._net_tensor(camera, len(part)), ident,
                                   reduce=False, **self._loss_kw())
            total += float(per.sum())
        return total / len(batch)

    def _photometric_round(self, train: list[Triplet], stamp: float
                           ) -> tuple[Camera, float, dict[str, float], None] | Estimate:
        """steps_per_round photometric steps -> (net-size camera, mean loss, rotation rates deg/keyframe), or the
        held Estimate of a diverged round."""
        cfg = self.config
        kw = self._loss_kw()
        snapshot = self._snapshot()
        losses, values, rots = [], [], []
        for step in range(cfg.steps_per_round):
            idx = self.rng.choice(len(train), size=cfg.triplets_per_step, replace=len(train) < cfg.triplets_per_step)
            batch = [train[i] for i in idx]
            frames, depth, ident = self._stack(batch)
            T_prev, T_next, rot = self._poses(batch)
            K = self._learned(len(batch))
            loss = photometric_loss(frames, depth, T_prev, T_next, K, ident, **kw)
            if not torch.isfinite(loss):
                return self._diverged(snapshot, step, batch, stamp)
            self.optimizer.zero_grad(set_to_none=True)
            motion_opts = [t.cache["motion_opt"] for t in batch if "motion_opt" in t.cache] if cfg.pose_refine else []
            for o in motion_opts:
                o.zero_grad(set_to_none=True)
            loss.backward()
            if not all(bool(torch.isfinite(p.grad).all()) for p in self.intrinsics.trainable_parameters()
                       if p.grad is not None):
                return self._diverged(snapshot, step, batch, stamp)
            self.optimizer.step()
            for o in dict.fromkeys(motion_opts):  # a triplet drawn twice in a batch steps once
                o.step()
            self.steps += 1
            losses.append(float(loss.detach()))
            rots.append(rot.detach().abs().reshape(-1, 3).mean(0))
            if step >= cfg.steps_per_round // 2:
                values.append(self.intrinsics.values().detach().double().cpu().numpy())
        raw = self._camera(dict(zip(self.param_names, np.mean(values, axis=0).tolist())), cfg.net_width,
                           cfg.net_height)
        # axis-angle components: x = pitch (y down, z forward), y = yaw.
        rate = torch.stack(rots).mean(0) * 180.0 / math.pi
        return raw, float(np.mean(losses)), {"yaw": float(rate[1]), "pitch": float(rate[0])}, None

    def _gate_round(self, raw: Camera, loss: float, rates: dict[str, float], uncertainty: dict[str, float] | None,
                    train: list[Triplet], held: list[Triplet], stamp: float) -> Estimate:
        """Aggregate the round's net-size estimate with the recent ones, check excitation, and let the gate decide."""
        cfg = self.config
        names = self.param_names
        self.round_estimates.append(raw)
        med = {n: float(np.median([c.as_dict()[n] for c in self.round_estimates])) for n in names}
        net_candidate = self._camera(med, cfg.net_width, cfg.net_height)
        # Cross-check with image geometry where measured: a parameter counts as excited only when both agree.
        geo = [f.geo_rot for t in train for f in t.frames[1:] if f.geo_rot is not None and "T" not in t.cache]
        if geo:
            g = np.mean(np.array(geo), axis=0)
            rates = {"yaw": min(rates["yaw"], float(g[1])), "pitch": min(rates["pitch"], float(g[0])),
                     "yaw_net": rates["yaw"], "pitch_net": rates["pitch"],
                     "yaw_geometry": float(g[1]), "pitch_geometry": float(g[0])}
        shape = names[len(PARAM_NAMES):]     # a fisheye's shape parameters: observed by any rotation, like cx, cy
        obs = observability(rates, cfg.gate.min_excitation_deg, cfg.aspect_tie, shape)
        obs = {**obs, **{n: False for n in self.held_axes}}  # held for a narrow field of view
        rot = math.hypot(rates["yaw"], rates["pitch"])
        focal = max(rates["pitch"], rates["yaw"])
        excitation = {"fx": focal if cfg.aspect_tie else rates["yaw"], "fy": focal if cfg.aspect_tie else rates["pitch"],
                      "cx": rot, "cy": rot, **{n: rot for n in shape}, **rates}
        with self._lock:
            published = self.published
            size = self.image_size
        candidate = net_candidate.scaled(*size)
        # Outside the lock: the A/B test costs pose fits, and add_frame (the node's ingest) must not wait on it.
        # published cannot change meanwhile: reset / set_reference wait for the round lock.
        decision = self.gate.decide(candidate, published, rates, lambda cam: self.held_out_loss(cam, held),
                                    uncertainty)
        with self._lock:
            if decision.accepted and self.image_size == size:  # a size change meanwhile rescaled published
                self.state.accept(decision.camera)
            self.rounds += 1
            return Estimate(self.rounds, stamp, candidate, raw.scaled(*size), loss,
                            decision.loss_published, decision.loss_candidate, excitation, obs, decision,
                            self.published)


def narrow_axes(cam: PinholeCamera, min_fov_deg: float) -> tuple[str, ...]:
    """Principal-point coordinates to hold: those whose axis spans less than `min_fov_deg` of field of view.

    Why: with free poses a principal-point shift is nearly a rotation; only the perspective (second-order) part of
    the flow tells them apart, and it grows with the squared field of view. On a KITTI-like 3.3:1 image (~81 deg
    across, ~29 deg high) cy drifted from a 2.7 px error to +4..+7 px on synthetic turns while fx and cx converged,
    so cy is held at its published value there (as SfM tools hold the principal point by default)."""
    held = []
    for name, c, f, size in (("cx", cam.cx, cam.fx, cam.width), ("cy", cam.cy, cam.fy, cam.height)):
        fov = math.degrees(math.atan((c + 0.5) / f) + math.atan((size - 0.5 - c) / f))
        if fov < min_fov_deg:
            held.append(name)
    return tuple(held)


def _fmt_cam(cam: Camera) -> str:
    return f"fx {cam.fx:.2f} fy {cam.fy:.2f} cx {cam.cx:.2f} cy {cam.cy:.2f}"


def _motion_rows(aa: torch.Tensor, tr: torch.Tensor) -> torch.Tensor:
    """The decoder's (2B, 3) axis-angle and translation, rows [:B] (prev, cur), [B:] (cur, next) -> (B, 2, 6)."""
    n = len(aa) // 2
    return torch.stack([torch.cat([aa[:n], tr[:n]], 1), torch.cat([aa[n:], tr[n:]], 1)], 1)


def _rotvec(T: torch.Tensor) -> torch.Tensor:
    """(4, 4) -> (3,) axis-angle of its rotation."""
    from selfcal_ros.core.geometry import matrix_to_axis_angle

    return matrix_to_axis_angle(T[None, :3, :3])[0]

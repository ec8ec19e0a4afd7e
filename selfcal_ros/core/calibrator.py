"""OnlineCalibrator: frames in -> keyframes -> estimation rounds -> gated estimates of K.

ROS-free and synchronous, so `selfcal replay` and the node drive exactly the same code, and a replay is
deterministic for a seed. The calibrator only orchestrates (docs/DESIGN.md §2):
- intake (add_frame): frames -> keyframes (core/keyframes.py) -> the triplet buffer and the window's tracker;
  the image work is core/calib/frontend.py;
- a round (run_round): the estimator (core/calib/estimators/: window, the pinhole default; bundle, the fisheye
  default; photometric) proposes a K with its evidence; with the window, the learned path (core/calib/learning.py)
  then takes `learn_steps` gradient steps of the IntrinsicNet and the pose decoder, and its K may veto the move;
  the gate (core/gate.py) decides on the proposal, with the estimator's held-out cost as its A/B;
- the state (core/calib/state.py): nominal, reference and published K, changed only by its transitions.
The nets (core/calib/nets.py): depth net and pose encoder frozen, pose decoder and IntrinsicNet fine-tuned.
"""
from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass, fields, replace
from typing import Any, Callable

import numpy as np
import torch

from selfcal_ros.core.calib.config import CalibratorConfig
from selfcal_ros.core.calib.estimators import ESTIMATORS, Estimator, NoProposal, RoundInput
from selfcal_ros.core.calib.estimators.photometric import PhotometricEstimator
from selfcal_ros.core.calib.estimators.triplet_bundle import TripletBundleEstimator
from selfcal_ros.core.calib.estimators.window import WindowRounds
from selfcal_ros.core.calib.frontend import ImageCircle, resize_nearest, to_net_tensor, track_grey
from selfcal_ros.core.calib.learned import LearnedEstimate
from selfcal_ros.core.calib.learning import OnlineLearning
from selfcal_ros.core.calib.nets import TripletNets
from selfcal_ros.core.calib.state import CalibrationState
from selfcal_ros.core.calib.types import Camera, DepthFn, fmt_camera
from selfcal_ros.core.calib.view_loss import identity_loss, photometric_loss
from selfcal_ros.core.calib.window_estimator import WindowEstimator
from selfcal_ros.core.cameras.models import CameraModel, PARAM_NAMES, get_camera_model
from selfcal_ros.core.cameras.distorted import NO_LENS, DistortedPinhole, LensDistortion
from selfcal_ros.core.gate import ConfidenceGate, GateConfig, GateDecision, HoldReason
from selfcal_ros.core.keyframes import Keyframe, KeyframeSelector, TripletBuffer, frame_problem
from selfcal_ros.core.pose_init import rotation_rates
from selfcal_ros.errors import UserError

__all__ = ["Camera", "CalibratorConfig", "DepthFn", "Estimate", "OnlineCalibrator", "check_distortion",
           "identity_loss", "photometric_loss", "resize_nearest", "to_net_tensor"]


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
        self.camera_model: CameraModel = get_camera_model(cfg.camera_model)
        self.fisheye = cfg.camera_model != "pinhole"
        # Fisheye: the model warps, depth is the range, and the image circle is measured from the keyframes.
        self.circle = ImageCircle(cfg.net_width, cfg.net_height) if self.fisheye else None
        for cam in (nominal, start):
            self._check_camera(cam)
        self.estimator = (("bundle" if self.fisheye else "window") if cfg.estimator == "auto" else cfg.estimator)
        if self.estimator not in ESTIMATORS:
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
        self.nets = TripletNets(model, cfg, self.device, self.camera_model, depth_fn, self._lens_mask,
                                lambda: self.published)
        self.model = self.nets.model
        self.learning: OnlineLearning | None = None
        if self.estimator == "window":
            self.method: Estimator = WindowRounds(self.window, self.nets.predict_depth, lambda: self.config)
            self.learning = OnlineLearning(self.nets, self.window, self._discard)
        elif self.estimator == "bundle":
            self.method = TripletBundleEstimator(self.nets, self.published)
        else:
            self.method = PhotometricEstimator(self.nets)
        self.frames_seen = 0
        self.keyframes = 0
        self.keyframes_since_round = 0
        self.rounds = 0
        self.steps = 0
        self._last_stamp: float | None = None
        self._kf_index = 0
        self._last_kf_grey: np.ndarray | None = None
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

    @property
    def intrinsics(self):
        """The IntrinsicNet being fine-tuned (core/networks/intrinsics.py)."""
        return self.nets.intrinsics

    @property
    def decoder(self) -> torch.nn.Module:
        """The pose decoder being fine-tuned."""
        return self.nets.decoder

    @property
    def net_steps(self) -> int:
        """Gradient steps of the nets so far (the learned path)."""
        return self.learning.net_steps if self.learning is not None else 0

    def _check_camera(self, cam: Camera | None) -> None:
        """UserError unless `cam` is of the configured camera model (None passes)."""
        got = cam.model_name if cam is not None else None
        if cam is not None and got != self.config.camera_model:
            raise UserError(f"camera_model {self.config.camera_model} needs a {self.config.camera_model} camera, got "
                            f"{got}" + (" (convert an equidistant camera_info with cameras.registry.camera_from_info)"
                                        if self.fisheye else ""))

    @property
    def param_names(self) -> tuple[str, ...]:
        """fx, fy, cx, cy, then the fisheye model's shape parameters (or a refined lens' k1, k2)."""
        return tuple(self.nominal.as_dict()) if self.config.refine_distortion else self.camera_model.param_names

    def _lensed(self, cam: Camera | None) -> Camera | None:
        """With refine_distortion, a pinhole camera carries its lens: its own when it has one, else the held D
        (a zero D without one). Unchanged otherwise."""
        if cam is None or not self.config.refine_distortion or cam.lens is not None:
            return cam
        return DistortedPinhole.of(cam, self.window.distortion or NO_LENS)

    @property
    def held_axes(self) -> tuple[str, ...]:
        """The parameters the estimator holds at the published value (its own, set at each restart)."""
        return self.method.held_axes

    def _reset_learning(self, start: Camera) -> None:
        """Every estimate restarts from `start`: the nets, the estimator, the learned path's history, the gate."""
        self.method.restart(start)
        self.nets.reset(start, self.held_axes)
        if self.learning is not None:
            self.learning.restart()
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
            self.nets.set_rates(self.config)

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
                if self.circle is not None:
                    self.circle.clear()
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
                          grey=track_grey(image, cfg.track_max_width) if self.estimator in ("bundle", "window")
                          else None)
            self._kf_index += 1
            prev = self._last_kf_grey
            self._last_kf_grey = grey
            cam_net = self.published.scaled(cfg.net_width, cfg.net_height)
            if self.circle is not None:
                self.circle.add(tensor)
        # The image-geometry rotation cross-checks the triplet estimators' gate only; the window measures its own.
        if prev is not None and prev.shape == grey.shape and self.estimator != "window":
            kf.geo_rot = rotation_rates(prev, grey, cam_net, self.nets.lens_numpy())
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

    def _lens_mask(self) -> torch.Tensor | None:
        """(1, 1, h, w) bool image circle at the net size from the keyframes so far (fisheye); None for pinhole."""
        return self.circle.mask(self.device) if self.circle is not None else None

    def _discard(self, triplets: list, note: str) -> None:
        """Triplets leave the buffer (a non-finite depth), with an event."""
        with self._lock:
            self.buffer.discard(triplets)
            self._events.append(note)

    def ready(self) -> bool:
        """Enough triplets for a round: at least 2 for training and 1 held out for the A/B test."""
        with self._lock:
            return len(self.buffer.train()) >= 2 and len(self.buffer.held_out(1)) >= 1

    # -- a round -------------------------------------------------------------------------------------------
    def run_round(self) -> Estimate:
        """One round of the estimator, the learned path (window) and the gate. Raises RuntimeError when not ready()."""
        with self._round_lock:
            return self._run_round()

    def _run_round(self) -> Estimate:
        cfg = self.config
        with self._lock:
            if not self.ready():
                raise RuntimeError("run_round() called before ready()")
            size = self.image_size
            inp = RoundInput(self.buffer.train(), self.buffer.held_out(cfg.holdout_triplets),
                             self.buffer.triplets[-1].frames[2].stamp, self.published, self.nominal.scaled(*size),
                             size, tuple(n for n in PARAM_NAMES if n not in self.held_axes))
            self.keyframes_since_round = 0
        prop = self.method.run_round(inp)
        self.steps += prop.steps
        learned = None
        # The nets adapt to the camera's own video whether or not this window observes K (a straight road too).
        if self.learning is not None and cfg.learn_online:
            with self._lock:
                train = self.buffer.train()
            learned = self.learning.round(train, inp.stamp, size)
            if isinstance(learned, NoProposal):
                return self._hold(learned, inp.stamp)
        if isinstance(prop, NoProposal):
            return self._hold(prop, inp.stamp, learned)
        published = inp.published
        # Outside the lock: the A/B test costs solves, and add_frame (the node's ingest) must not wait on it.
        # published cannot change meanwhile: reset / set_reference wait for the round lock.
        decision = self.gate.decide(prop.candidate, published, prop.rates, self.method.held_out_cost,
                                    prop.uncertainty, prop.observed, prop.sigma_px, prop.why)
        # Both outcomes state what the geometry says K is (move to the candidate / stay): the learned K must not
        # contradict either.
        if decision.code in (HoldReason.ACCEPTED, HoldReason.NO_CHANGE) and learned is not None \
                and math.isfinite(learned.sigma_rel):
            decision = self.learning.cross_check(decision, learned, prop.sigma_px.get("fx", math.inf), published)
        excitation = prop.excitation
        if cfg.refine_distortion:    # px at the image rim: the candidate lens against the published one, and the
            excitation = {**excitation, "lens_shift_px": published.shape_distance_px(prop.candidate),
                          "lens_spread_px": self.gate.shape_spread_px()}     # spread over the stable rounds
        with self._lock:
            taken = decision.accepted and self.image_size == size   # a size change meanwhile rescaled published
            if taken:
                self.state.accept(decision.camera)
            self.rounds += 1
            if taken and learned is not None:
                self.learning.anchor(decision.camera)
            return Estimate(self.rounds, inp.stamp, prop.candidate, prop.raw, prop.loss, decision.loss_published,
                            decision.loss_candidate, excitation, prop.observable, decision, self.published, learned)

    def _hold(self, why: NoProposal, stamp: float, learned: LearnedEstimate | None = None) -> Estimate:
        """A round that produced no estimate: the published K stays, with the reason (and the learned path's K)."""
        with self._lock:
            if why.discard:   # a target whose depth itself is not finite (a failing depth backend) diverges each round
                self.buffer.discard(list(why.discard))
            self.rounds += 1
            published = self.published
            reason = f"hold: {why.reason}; {fmt_camera(published)} kept"
            if why.event:
                self._events.append(reason)
            none = {n: False for n in self.param_names}
            decision = GateDecision(False, reason, 0.0, published, published, none, code=why.code)
            return Estimate(self.rounds, stamp, published, published, float("nan"), None, None, {}, none,
                            decision, published, learned)

    # -- the learned path's losses (tests, benchmarks) --------------------------------------------------------
    def learned_loss(self, triplets: list | None = None) -> float:
        """The learned path's objective at the nets' current state over `triplets` (default: the buffer's training
        triplets), without a step: how well the nets fit the buffer."""
        with self._lock:
            triplets = list(triplets if triplets is not None else self.buffer.train())
        return self._learning().loss(triplets)

    def learned_photometric_loss(self, triplets: list) -> float:
        """Monodepth2's photometric loss of the nets as they stand on `triplets` (e.g. held-out ones)."""
        return self._learning().photometric(triplets)

    def _learning(self) -> OnlineLearning:
        if self.learning is None:
            raise UserError(f"the learned path runs with estimator window, not {self.estimator}")
        return self.learning

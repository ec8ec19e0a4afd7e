"""The calibrator's configuration: every field is a node parameter of the same name (selfcal_ros/params.py)."""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

from selfcal_ros.core.gate import GateConfig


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
    # Settled: the learned focal's last 3 rounds within this (relative). One step moves it ~0.5 % (lr_intrinsics on
    # the sigmoid's logit near mid-range), so within one step in 2 x learn_steps steps: the steps no longer agree.
    learned_settle: float = 0.005
    seed: int = 0
    gate: GateConfig = field(default_factory=GateConfig)

    @classmethod
    def from_params(cls, params: dict[str, Any]) -> CalibratorConfig:
        """From the parameter table (`selfcal_ros.params`): unknown keys are ignored."""
        own = {f.name for f in fields(cls)} - {"gate"}
        gate_names = {f.name for f in fields(GateConfig)}
        return cls(**{k: v for k, v in params.items() if k in own},
                   gate=GateConfig(**{k: v for k, v in params.items() if k in gate_names}))

"""The recalibrator's parameters: one table shared by the node (ROS parameters) and `selfcal replay` (YAML).

ROS-free on purpose, so replay and tests validate parameters exactly as the node does.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from selfcal_ros.errors import UserError


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: Any
    description: str
    min: float | None = None
    max: float | None = None
    choices: tuple[str, ...] | None = None
    read_only: bool = False  # True: needs a restart (device, model), not changeable at run time
    step: int | None = None  # integers: the value must be a multiple of this (net sizes: the encoder's stride)


PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("device", "auto", "Torch device for fine-tuning: auto (cuda if present), cpu or cuda",
              choices=("auto", "cpu", "cuda"), read_only=True),
    ParamSpec("model_path", "", "Checkpoint to fine-tune; empty = the bundled default model", read_only=True),
    ParamSpec("camera_model", "pinhole", "Camera model learned by the IntrinsicNet",
              choices=("pinhole", "ucm", "eucm", "ds"), read_only=True),
    ParamSpec("net_width", 0, "Network input width in pixels, a multiple of 32 (K is rescaled to the image size); "
              "0 = the checkpoint's training width", 0, 2048, read_only=True, step=32),
    ParamSpec("net_height", 0, "Network input height in pixels, a multiple of 32; 0 = the checkpoint's training "
              "height", 0, 1024, read_only=True, step=32),
    ParamSpec("calibration_file", "", "camera_info YAML where accepted calibrations are persisted; empty = "
              "$HOME/.ros/selfcal_ros/<camera_name>.yaml"),
    ParamSpec("estimator", "auto", "How a round estimates K: window (pinhole: corner tracks kept across the "
              "keyframe window, a GTSAM bundle adjustment with one shared calibration, a geometric A/B gate), "
              "bundle (sparse bundle adjustment of corners tracked through each triplet, free poses and corner "
              "depths, the learned depth as prior), photometric (the IntrinsicNet fine-tuned on the photometric "
              "loss); auto = window for pinhole, bundle for a fisheye",
              choices=("auto", "bundle", "photometric", "window"), read_only=True),
    ParamSpec("window_keyframes", 64, "Window estimator: keyframes in the sliding window", 8, 1000, read_only=True),
    ParamSpec("min_window_rotation_deg", 5.0, "Window estimator: rotation range about an axis across the window "
              "before the parameters it excites may change (yaw: fx, cx; pitch: fy, cy)", 0.0, 180.0),
    ParamSpec("max_sigma_px", 4.0, "Window estimator: largest 1-sigma (image pixels, inflated) of a cx / cy that "
              "may change", 0.01, 1000.0),
    ParamSpec("ba_shape", False, "Bundle estimator, fisheye: also learn the shape parameters (alpha, beta, xi); "
              "off = they keep the published values (fx and the shape trade, see the README)"),
    ParamSpec("refine_distortion", False, "Window estimator, pinhole: also estimate the lens' k1, k2 (plumb_bob; p1, "
              "p2 held); published with K as CameraInfo D, gated by the pixels they move the image rim. Off = the "
              "nominal D is held"),
    ParamSpec("track_max_width", 1280, "Window and bundle estimators: corners are tracked at the image size, "
              "downscaled to at "
              "most this width; 0 = always the image size", 0, 16384, read_only=True),
    ParamSpec("ba_prior_weight", 0.01, "Bundle estimator: weight of the learned depth prior, (log z - log z_net)^2 "
              "per corner against a squared pixel of reprojection error", 0.0, 100.0),
    ParamSpec("ba_huber_px", 1.0, "Bundle estimator: Huber threshold of the reprojection error (tracking pixels)",
              0.01, 100.0),
    ParamSpec("steps_per_round", 10, "Steps in one round: photometric fine-tuning steps, or Levenberg-Marquardt "
              "iterations of the bundle estimator", 1, 1000),
    ParamSpec("triplets_per_step", 4, "Triplets per fine-tuning batch", 1, 64),
    ParamSpec("learn_online", True, "Window estimator: after each geometric round, steps_per_round gradient steps "
              "of the IntrinsicNet and the pose net (photometric loss, tracked-corner reprojection, a pull toward "
              "the bundle's rotations); its K is a second estimate the gate cross-checks"),
    ParamSpec("learn_steps", 4, "Learned path: gradient steps per round (CPU: ~0.15 s each at 320x96 with 4 "
              "triplets)", 1, 1000),
    ParamSpec("corner_weight", 0.1, "Learned path: weight of the tracked corners' Huber reprojection error (net "
              "px)", 0.0, 100.0),
    ParamSpec("pose_pull_weight", 0.01, "Learned path: weight of the Huber (0.5 deg) gap between the pose net's "
              "and the bundle's rotations, once the window solves the focal", 0.0, 100.0),
    ParamSpec("learned_sigma_floor", 0.05, "Learned path: least relative 1-sigma of its focal (the accuracy it is "
              "trusted to; measured in bench/results/learned.json)", 1e-6, 1.0),
    ParamSpec("max_disagreement_sigmas", 3.0, "An accept holds when the learned and the geometric focal are further "
              "outside the span from the published to the geometric focal than this many combined 1-sigmas, once the "
              "learned focal has settled", 0.0, 1000.0),
    ParamSpec("learned_settle", 0.005, "Learned path: its focal has settled when its last 3 rounds lie within this "
              "(relative; one gradient step moves it ~0.5 %); only a settled learned focal can hold an accept",
              1e-6, 1.0),
    ParamSpec("buffer_size", 64, "Most triplets kept in the buffer (oldest dropped)", 3, 10000),
    ParamSpec("lr_intrinsics", 1e-2, "Adam learning rate of the IntrinsicNet", 0.0, 1.0),
    ParamSpec("lr_pose", 1e-4, "Adam learning rate of the pose net (decoder; used when pose_refine is off)",
              0.0, 1.0),
    ParamSpec("pose_refine", True, "Free per-triplet poses (PnP start, refined with K) instead of fine-tuning the "
              "pose net; the A/B test then re-fits the held-out poses for each K"),
    ParamSpec("lr_pose_refine", 1e-4, "Adam learning rate of the per-triplet poses (rad, depth units)", 0.0, 1.0),
    ParamSpec("ab_pose_steps", 20, "Pose-only refinement steps per camera in the A/B test", 0, 1000),
    ParamSpec("min_principal_point_fov_deg", 40.0, "Photometric estimator: cx / cy is held at its published value "
              "when the image spans less field of view than this along its axis (too narrow to observe it); 0 = "
              "always learn", 0.0, 180.0),
    ParamSpec("min_keyframe_motion_px", 1.0, "Median image motion (px at net size) below which a frame is skipped",
              0.0, 100.0),
    ParamSpec("max_time_gap_s", 0.5, "Largest gap between frames of one triplet", 0.001, 60.0),
    ParamSpec("aspect_tie", True, "Tie fy = fx * nominal aspect ratio"),
    ParamSpec("stable_rounds", 3, "Rounds over which an estimate must be stable before it is accepted", 1, 100),
    ParamSpec("stability_tol", 0.005, "Largest relative spread of fx over the stable rounds", 0.0, 1.0),
    ParamSpec("max_deviation", 0.3, "Largest relative deviation from the nominal K that is plausible", 0.0, 1.0),
    ParamSpec("min_loss_gain", 0.0, "Relative photometric-loss gain over the published K needed to accept",
              0.0, 1.0),
    ParamSpec("min_excitation_deg", 0.2, "Rotation (deg per keyframe step) that makes a parameter observable: "
              "yaw for fx, pitch for fy, any rotation for cx and cy", 0.0, 10.0),
    ParamSpec("min_change", 0.001, "Proposals closer than this (relative to fx) to the published K are held",
              0.0, 1.0),
    ParamSpec("min_change_sigmas", 0.5, "Window estimator: a parameter moves only when the candidate is this many "
              "(inflated) 1-sigmas away from its published value", 0.0, 100.0),
    ParamSpec("departure_sigmas", 2.5, "Window estimator: a parameter still at its nominal value leaves it only "
              "when the candidate is this many 1-sigmas away", 0.0, 100.0),
    ParamSpec("max_refine_sigmas", 5.0, "Window estimator: an accepted value is not replaced by a candidate more "
              "than this many combined 1-sigmas away (a changed camera or a broken solve: hold, inconsistent)",
              0.0, 1000.0),
    ParamSpec("min_departure_gain", 0.003, "Window estimator: relative held-out reprojection-cost gain the A/B "
              "test must exceed when a parameter leaves its nominal value", 0.0, 1.0),
    ParamSpec("refine_loss_tolerance", 0.002, "Window estimator: refining an accepted K, the A/B test may score "
              "the candidate this much (relative held-out cost) above the published K", 0.0, 1.0),
    ParamSpec("max_uncertainty", 0.02, "Window and bundle estimators: largest 1-sigma of a changed "
              "focal length (relative to fx; bundle: also "
              "cx, cy in pixels / fx) from the adjustment's normal equations", 0.0, 1.0),
    ParamSpec("aggregate_rounds", 5, "Rounds whose estimates are combined (median) into the candidate", 1, 100),
    ParamSpec("holdout_every", 4, "Every n-th triplet is held out of training for the A/B test", 2, 100),
    ParamSpec("holdout_triplets", 8, "Most recent held-out triplets the A/B test uses", 1, 100),
    ParamSpec("keyframes_per_round", 2, "New keyframes between rounds (replay schedule; the node runs rounds as "
              "fast as it can)", 1, 1000),
    ParamSpec("idle_rounds", 5, "Rounds still run on an unchanged buffer once new keyframes stop", 0, 10000),
    ParamSpec("camera_name", "camera", "camera_name written into the calibration file", read_only=True),
    ParamSpec("depth_backend", "torch", "Frozen depth: torch (the checkpoint's depth net) or onnx (onnxruntime "
              "export of it, see `selfcal export`)", choices=("torch", "onnx"), read_only=True),
    ParamSpec("onnx_depth_path", "", "depth.onnx for depth_backend onnx; empty = depth.onnx next to the checkpoint",
              read_only=True),
    ParamSpec("threads", 1, "torch intra-op threads for the fine-tuning (small tensors gain little from more; "
              "1 avoids OpenMP spin-waits stealing CPU from the rest of the vehicle stack); 0 = torch's default",
              0, 256, read_only=True),
    ParamSpec("diagnostics_period_s", 1.0, "Period of /diagnostics messages", 0.05, 60.0),
    ParamSpec("queue_size", 8, "Most decoded frames waiting for the worker (older ones are dropped)", 1, 1000),
    ParamSpec("image_reliability", "auto", "QoS reliability of the image subscriptions: auto (best effort, which "
              "matches every publisher, until every publisher offers reliable, then reliable: best-effort 1.4 MB "
              "frames lose whole samples to one lost fragment), reliable, or best_effort",
              choices=("auto", "reliable", "best_effort"), read_only=True),
    ParamSpec("seed", 0, "Random seed of the fine-tuning", 0, 2**31 - 1, read_only=True),
)

SPECS: dict[str, ParamSpec] = {p.name: p for p in PARAMS}


def check_value(name: str, value: Any) -> Any:
    """Return `value` (ints widened to float where the default is float) or raise UserError naming the problem."""
    spec = SPECS.get(name)
    if spec is None:
        raise UserError(f"unknown parameter '{name}' (known: {', '.join(SPECS)})")
    want = type(spec.default)
    if want is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if type(value) is not want:
        raise UserError(f"parameter '{name}' must be {want.__name__}, got {type(value).__name__} {value!r}")
    if want is float and not math.isfinite(value):
        raise UserError(f"parameter '{name}' must be finite, got {value!r}")
    if spec.min is not None and not (spec.min <= value <= spec.max):
        raise UserError(f"parameter '{name}' = {value!r} is out of range [{spec.min}, {spec.max}]")
    if spec.step and value % spec.step:
        raise UserError(f"parameter '{name}' = {value!r} must be a multiple of {spec.step}")
    if spec.choices is not None and value not in spec.choices:
        raise UserError(f"parameter '{name}' = {value!r} is not one of {', '.join(spec.choices)}")
    return value


def defaults() -> dict[str, Any]:
    return {p.name: p.default for p in PARAMS}


def load_params_yaml(path: str, node_name: str = "recalibrator") -> dict[str, Any]:
    """Read a ROS 2 parameter file (`<node>: ros__parameters: {...}` or `/**:`) into a checked dict over defaults."""
    import yaml

    try:
        with open(path, encoding="utf-8") as f:
            doc = yaml.safe_load(f)
    except OSError as e:
        raise UserError(f"cannot read parameter file {path}: {e.strerror}") from None
    except yaml.YAMLError as e:
        raise UserError(f"parameter file {path} is not valid YAML: {str(e).splitlines()[0]}") from None
    params = defaults()
    if doc is None:
        return params
    if not isinstance(doc, dict):
        raise UserError(f"parameter file {path}: expected a mapping of node names")
    for key in (node_name, f"/{node_name}", "/**"):
        section = doc.get(key)
        if section is None:
            continue
        if not isinstance(section, dict) or not isinstance(section.get("ros__parameters"), dict):
            raise UserError(f"parameter file {path}: '{key}' must hold a 'ros__parameters' mapping")
        for name, value in section["ros__parameters"].items():
            params[name] = check_value(name, value)
    return params

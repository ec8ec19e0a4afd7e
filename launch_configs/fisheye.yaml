# Parameters for a surround-view fisheye camera (parking; 180-200 deg lenses), e.g. 640x480 or 1280x960 images.
# camera_model ds (Double Sphere, Usenko et al. 2018): the nominal `equidistant` camera_info is converted to it, and
# the calibration is published as `equidistant` K, D fitted to the learned model (the fit RMS on /diagnostics).
# The net keeps the 4:3 aspect at 256x192. The bundle estimator learns fx, fy, cx, cy and holds the lens shape
# (xi, alpha) at the published values (ba_shape); the bundled model was trained on pinhole images only, and its
# depth serves here as the bundle adjustment's prior (measured: 24-frame 320x240 DS turns, 10 % nominal, fx +0.97 %).
recalibrator:
  ros__parameters:
    device: auto
    model_path: ""
    camera_model: ds
    net_width: 256
    net_height: 192
    calibration_file: ""
    estimator: auto
    window_keyframes: 64
    min_window_rotation_deg: 5.0
    max_sigma_px: 4.0
    ba_shape: false
    refine_distortion: false
    track_max_width: 1280
    ba_prior_weight: 0.01
    ba_huber_px: 1.0
    steps_per_round: 10
    triplets_per_step: 4
    learn_online: true
    learn_steps: 4
    corner_weight: 0.1
    pose_pull_weight: 0.01
    learned_sigma_floor: 0.05
    max_disagreement_sigmas: 3.0
    learned_settle: 0.005
    buffer_size: 64
    lr_intrinsics: 0.01
    lr_pose: 0.0001
    pose_refine: true
    lr_pose_refine: 0.0001
    ab_pose_steps: 20
    min_principal_point_fov_deg: 40.0
    min_keyframe_motion_px: 1.0
    max_time_gap_s: 0.5
    aspect_tie: true
    min_excitation_deg: 0.2
    stable_rounds: 3
    stability_tol: 0.005
    max_deviation: 0.3
    min_loss_gain: 0.0
    min_change: 0.001
    min_change_sigmas: 0.5
    departure_sigmas: 2.5
    max_refine_sigmas: 5.0
    min_departure_gain: 0.003
    refine_loss_tolerance: 0.002
    max_uncertainty: 0.02
    aggregate_rounds: 5
    holdout_every: 4
    holdout_triplets: 8
    keyframes_per_round: 2
    idle_rounds: 5
    camera_name: camera
    depth_backend: torch
    onnx_depth_path: ""
    threads: 1
    diagnostics_period_s: 1.0
    queue_size: 8
    image_reliability: auto
    seed: 0

# Parameters for KITTI raw drives converted with `selfcal kitti2bag` (1242x375 rectified colour, 10 Hz).
# KITTI's rectified pixels are square (fx = fy), so the aspect tie holds; the net keeps the 3.3:1 aspect.
recalibrator:
  ros__parameters:
    device: auto
    model_path: ""
    camera_model: pinhole
    net_width: 0
    net_height: 0
    estimator: auto
    ba_shape: false
    refine_distortion: false
    track_max_width: 1280
    ba_prior_weight: 0.01
    ba_huber_px: 1.0
    steps_per_round: 10
    triplets_per_step: 4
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
    max_uncertainty: 0.02
    aggregate_rounds: 5
    keyframes_per_round: 2
    idle_rounds: 5
    camera_name: kitti_image_02

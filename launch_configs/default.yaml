# Default parameters of the recalibrator node (ros2 run selfcal_ros recalibrator --ros-args --params-file THIS).
recalibrator:
  ros__parameters:
    device: auto
    model_path: ""
    camera_model: pinhole
    net_width: 320
    net_height: 96
    steps_per_round: 10
    triplets_per_step: 4
    buffer_size: 64
    lr_intrinsics: 0.01
    lr_pose: 0.0001
    aspect_tie: true
    stable_rounds: 3
    stability_tol: 0.005
    max_deviation: 0.3

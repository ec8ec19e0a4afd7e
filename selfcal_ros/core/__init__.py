"""ROS-free core of selfcal_ros (torch + numpy only; never imports rclpy).

camera.py    PinholeCamera (K at any resolution, CameraInfo fields, camera_info YAML), CameraModel / PinholeModel
geometry.py  backproject, transform, project, axis-angle <-> R, view synthesis (grid_sample)
losses.py    SSIM, photometric, min-reprojection + auto-mask, edge-aware smoothness
networks/    ResnetEncoder (torchvision keys), DepthDecoder, PoseDecoder, IntrinsicNet
model.py     ModelConfig, SelfCalModel (the three nets, the loss over triplets, checkpoints)
fisheye.py   UCM, EUCM, Double Sphere (learnable, registered with camera.py) and Kannala-Brandt camera models
fisheye_fit.py     Levenberg-Marquardt fits between models (equidistant K, D <-> native) over the valid FoV
fisheye_camera.py  FisheyeCamera: native fisheye intrinsics as plain data, equidistant CameraInfo both ways
"""

"""ROS-free core of selfcal_ros (torch + numpy only; never imports rclpy).

cameras/     Camera (one interface for every model), the registry, PinholeCamera, DistortedPinhole, FisheyeCamera,
             the torch CameraModels (pinhole, UCM, EUCM, Double Sphere, Kannala-Brandt), calibration YAML files
geometry.py  backproject, transform, project, axis-angle <-> R, view synthesis (grid_sample)
losses.py    SSIM, photometric, min-reprojection + auto-mask, edge-aware smoothness
networks/    ResnetEncoder (torchvision keys), DepthDecoder, PoseDecoder, IntrinsicNet
model.py     ModelConfig, SelfCalModel (the three nets, the loss over triplets, checkpoints)
calib/       the online calibrator's parts: front end, tracks, the window bundle, estimators, learning, state
files.py     atomic file replacement
"""

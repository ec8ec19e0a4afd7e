"""selfcal_ros: online self-supervised camera recalibration (Monodepth2 x IntrinsicNet) for ROS 2.

`selfcal_ros.core` and `selfcal_ros.data` never import rclpy; only `selfcal_ros.node` (and `selfcal play`) do.
"""
__version__ = "0.1.0"

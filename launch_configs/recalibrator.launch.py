"""Launch the recalibrator for a full ROS 2 install (needs launch_ros; not used by the tests).

  ros2 launch selfcal_ros recalibrator.launch.py params:=kitti.yaml camera:=/my_camera device:=cpu
params: a file name inside share/selfcal_ros/launch_configs, or a path; camera: the namespace of the
image_raw / camera_info topics (default /camera).
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def _node(context):
    params = LaunchConfiguration("params").perform(context)
    if not os.path.isabs(params):
        params = os.path.join(get_package_share_directory("selfcal_ros"), "launch_configs", params)
    camera = LaunchConfiguration("camera").perform(context).rstrip("/")
    overrides = {"device": LaunchConfiguration("device").perform(context)}
    return [Node(
        package="selfcal_ros", executable="recalibrator", name="recalibrator", output="screen",
        parameters=[params, overrides],
        remappings=[("/camera/image_raw", f"{camera}/image_raw"),
                    ("/camera/image_raw/compressed", f"{camera}/image_raw/compressed"),
                    ("/camera/camera_info", f"{camera}/camera_info"),
                    ("/camera/camera_info_calibrated", f"{camera}/camera_info_calibrated")],
    )]


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([
        DeclareLaunchArgument("params", default_value="default.yaml", description="parameter file"),
        DeclareLaunchArgument("camera", default_value="/camera", description="camera topic namespace"),
        DeclareLaunchArgument("device", default_value="auto", description="auto, cpu or cuda"),
        OpaqueFunction(function=_node),
    ])

"""The image subscription's reliability follows the camera's publishers (image_reliability: auto): reliable when
every publisher offers reliable (no fragment loss of 1.4 MB frames), best effort otherwise (so that sensor-data
drivers still match); fixed modes stay fixed. Frames flow in both."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import wait_for
from ros_helper import image_msg, in_process_node
from test_reliability_input import tiny_model  # noqa: F401  (fixture)


def _spin_until(nodes, predicate, timeout: float, what: str) -> None:
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor(context=nodes[0].context)
    for n in nodes:
        ex.add_node(n)
    try:
        wait_for(lambda: (ex.spin_once(timeout_sec=0.05), predicate())[1], timeout, what=what)
    finally:
        for n in nodes:
            ex.remove_node(n)


def test_auto_follows_the_publishers_and_frames_arrive_both_ways(ros_ctx, tiny_model, tmp_path):  # noqa: F811
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from sensor_msgs.msg import Image

    from selfcal_ros.node import IMAGE_TOPIC

    node = in_process_node(ros_ctx, {"model_path": str(tiny_model), "device": "cpu", "net_width": 64,
                                     "net_height": 64, "calibration_file": str(tmp_path / "cal.yaml")})
    cam = rclpy.create_node("qos_camera", context=ros_ctx)
    try:
        sub = node.image_subs[0]
        assert sub.mode == "auto" and not sub.reliable          # no publisher yet: best effort matches any
        reliable = cam.create_publisher(Image, IMAGE_TOPIC, QoSProfile(depth=10,
                                                                       reliability=ReliabilityPolicy.RELIABLE))
        _spin_until([node, cam], lambda: sub.reliable, 15, "the subscription turned reliable")
        assert any("subscribing reliable" in line for _, line in node.session.log.recent)
        img = (np.random.default_rng(0).random((48, 64, 3)) * 255).astype(np.uint8)
        _spin_until([node, cam], lambda: (reliable.publish(image_msg(img, 1.0 + 0.1 * node.session.received)),
                                          node.session.received >= 3)[1], 15, "frames over the reliable subscription")
        assert reliable.get_subscription_count() == 1
        # a second camera driver with sensor-data QoS: back to best effort, which both writers match
        best_effort = cam.create_publisher(Image, IMAGE_TOPIC, qos_profile_sensor_data)
        _spin_until([node, cam], lambda: not sub.reliable, 15, "the subscription turned best effort")
        before = node.session.received
        _spin_until([node, cam], lambda: (best_effort.publish(image_msg(img, 5.0 + 0.1 * node.session.received)),
                                          node.session.received >= before + 3)[1], 15, "frames from the best-effort one")
    finally:
        cam.destroy_node()
        node.destroy_node()


@pytest.mark.parametrize("mode", ["reliable", "best_effort"])
def test_a_fixed_mode_stays(ros_ctx, tiny_model, tmp_path, mode):  # noqa: F811
    node = in_process_node(ros_ctx, {"model_path": str(tiny_model), "device": "cpu", "net_width": 64,
                                     "net_height": 64, "calibration_file": str(tmp_path / "cal.yaml"),
                                     "image_reliability": mode})
    try:
        assert node.image_subs[0].reliability == mode and node.image_subs[0].update() is None
    finally:
        node.destroy_node()


def test_an_unknown_mode_is_refused():
    from selfcal_ros.errors import UserError
    from selfcal_ros.params import check_value

    with pytest.raises(UserError, match="image_reliability"):
        check_value("image_reliability", "always")


def test_a_second_of_frames_waits_while_the_executor_is_stalled(ros_ctx, tiny_model, tmp_path):  # noqa: F811
    """While the worker holds the GIL inside one GTSAM call the executor takes no message; the reader's history
    keeps what arrives meanwhile (Fast DDS's own threads receive it). 20 frames published with nobody spinning
    must all reach the callback afterwards (the sensor-data depth of 5 kept only the last 5)."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    from selfcal_ros.node import IMAGE_TOPIC
    from selfcal_ros.ros_qos import IMAGE_HISTORY_DEPTH

    n = 20
    assert IMAGE_HISTORY_DEPTH >= n
    node = in_process_node(ros_ctx, {"model_path": str(tiny_model), "device": "cpu", "net_width": 64,
                                     "net_height": 64, "calibration_file": str(tmp_path / "cal.yaml"),
                                     "image_reliability": "reliable"})
    cam = rclpy.create_node("stall_camera", context=ros_ctx)
    try:
        pub = cam.create_publisher(Image, IMAGE_TOPIC, QoSProfile(depth=n, reliability=ReliabilityPolicy.RELIABLE))
        _spin_until([node, cam], lambda: pub.get_subscription_count() == 1, 15, "the node subscribed")
        img = (np.random.default_rng(1).random((48, 64, 3)) * 255).astype(np.uint8)
        before = node.session.received
        for i in range(n):          # nobody spins: the executor is "stalled"
            pub.publish(image_msg(img, 10.0 + 0.1 * i))
        _spin_until([node, cam], lambda: node.session.received >= before + n, 15, f"all {n} frames after the stall")
        assert node.session.received == before + n
    finally:
        cam.destroy_node()
        node.destroy_node()

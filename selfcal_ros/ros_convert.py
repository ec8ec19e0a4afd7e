"""rclpy message <-> plain data: CameraInfo dicts (contract field names) and stamps. Only the node imports this."""
from __future__ import annotations

from builtin_interfaces.msg import Time
from sensor_msgs.msg import CameraInfo


def sec_to_stamp(t: float) -> Time:
    """Seconds -> builtin_interfaces/Time (nanoseconds rounded)."""
    ns = int(round(t * 1e9))
    return Time(sec=ns // 10**9, nanosec=ns % 10**9)


def camera_info_to_dict(msg: CameraInfo) -> dict:
    """sensor_msgs/CameraInfo -> {"width", "height", "distortion_model", "d", "k", "r", "p", "frame_id"}."""
    return {"width": int(msg.width), "height": int(msg.height), "distortion_model": str(msg.distortion_model),
            "d": [float(x) for x in msg.d], "k": [float(x) for x in msg.k], "r": [float(x) for x in msg.r],
            "p": [float(x) for x in msg.p], "frame_id": str(msg.header.frame_id)}


def dict_to_camera_info(info: dict, stamp: Time | None = None, frame_id: str | None = None) -> CameraInfo:
    """Plain data -> sensor_msgs/CameraInfo; stamp / frame_id override the header (frame_id defaults to info's)."""
    msg = CameraInfo()
    msg.width, msg.height = int(info["width"]), int(info["height"])
    msg.distortion_model = str(info.get("distortion_model") or "plumb_bob")
    msg.d = [float(x) for x in info.get("d", [])]
    msg.k = [float(x) for x in info["k"]]
    msg.r = [float(x) for x in info.get("r") or [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]]
    msg.p = [float(x) for x in info["p"]]
    msg.header.frame_id = frame_id if frame_id is not None else str(info.get("frame_id", ""))
    if stamp is not None:
        msg.header.stamp = stamp
    return msg

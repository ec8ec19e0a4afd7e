"""A tiny ROS 2 client for the node tests, run as its own process (so it gets the test's ROS_DOMAIN_ID):

  ros_helper.py listen OUT.json SECONDS [--info W H FX FY CX CY]   record calibrated CameraInfo + diagnostics
  ros_helper.py call reset|save                                     call ~/reset or ~/save (std_srvs/Trigger)
  ros_helper.py set W H FX FY CX CY                                 call set_camera_info
  ros_helper.py param NAME INT                                      set an int parameter of /recalibrator
  ros_helper.py feed                                                a scripted stream of bad input (see `feed`)
  ros_helper.py watch OUT.json SECONDS                              as listen, plus every diagnostics status
  ros_helper.py stream FRAMES RATE W H                              nominal info + moving synthetic frames

`listen` rewrites OUT.json after every message (the test polls it) and optionally keeps publishing a nominal
/camera/camera_info at 5 Hz.
"""
from __future__ import annotations

import json
import os
import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo
from sensor_msgs.srv import SetCameraInfo
from std_srvs.srv import Trigger


def info_msg(w: int, h: int, fx: float, fy: float, cx: float, cy: float) -> CameraInfo:
    m = CameraInfo(width=w, height=h, distortion_model="plumb_bob")
    m.d = [0.01, -0.02, 0.0, 0.0, 0.0]
    m.k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
    m.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    m.p = [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    m.header.frame_id = "cam"
    return m


def _dump_json(record: dict, out: str) -> None:
    """Write atomically, so the test process polling `out` never reads half a file."""
    tmp = out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(record, f)
    os.replace(tmp, out)


def listen(node, out: str, seconds: float, nominal: list[float] | None) -> None:
    record = {"infos": [], "diagnostics": {}}

    def dump():
        _dump_json(record, out)

    def on_info(m: CameraInfo):
        record["infos"].append({"width": m.width, "height": m.height, "k": list(m.k), "p": list(m.p),
                                "d": list(m.d), "frame_id": m.header.frame_id,
                                "stamp": m.header.stamp.sec + m.header.stamp.nanosec * 1e-9})
        dump()

    def on_diag(m: DiagnosticArray):
        for s in m.status:
            if "recalibrator" in s.name:
                record["diagnostics"] = {"message": s.message, "level": int.from_bytes(s.level, "little")
                                         if isinstance(s.level, bytes) else int(s.level),
                                         **{kv.key: kv.value for kv in s.values}}
                dump()

    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    node.create_subscription(CameraInfo, "/camera/camera_info_calibrated", on_info, latched)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    if nominal:
        pub = node.create_publisher(CameraInfo, "/camera/camera_info", 10)
        w, h, *k = nominal
        node.create_timer(0.2, lambda: pub.publish(info_msg(int(w), int(h), *k)))
    dump()
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.1)


def call(node, srv_type, name: str, request) -> None:
    client = node.create_client(srv_type, name)
    if not client.wait_for_service(timeout_sec=30):
        print(json.dumps({"error": f"service {name} not available"}))
        return
    future = client.call_async(request)
    rclpy.spin_until_future_complete(node, future, timeout_sec=60)
    res = future.result()
    print(json.dumps({"success": res.success, "message": getattr(res, "message", getattr(res, "status_message", ""))}))


def feed(node) -> None:
    """Bad input, in order: a NaN nominal, a valid nominal, a yuv422 image, 640x192 frames, 320x96 frames,
    a timestamp going backwards; each published a few times so best-effort delivery cannot lose all."""
    import numpy as np
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image

    info_pub = node.create_publisher(CameraInfo, "/camera/camera_info", qos_profile_sensor_data)
    img_pub = node.create_publisher(Image, "/camera/image_raw", qos_profile_sensor_data)
    deadline = time.monotonic() + 30
    while (img_pub.get_subscription_count() == 0 or info_pub.get_subscription_count() == 0) \
            and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.1)
    rng = np.random.default_rng(0)

    def image(w: int, h: int, t: float, encoding: str = "rgb8") -> Image:
        m = Image(width=w, height=h, encoding=encoding, step=w * 3)
        m.data = rng.integers(0, 255, (h, w, 3), dtype=np.uint8).tobytes()
        m.header.frame_id = "cam"
        m.header.stamp.sec, m.header.stamp.nanosec = int(t), int((t % 1) * 1e9)
        return m

    def send(pub, msg, n: int = 3):
        for _ in range(n):
            pub.publish(msg)
            time.sleep(0.1 if n > 3 else 0.05)

    # The publisher can see the subscription before the node has matched the publisher (discovery is not
    # symmetric): under load the first sends were lost (the suite at 244690f), so the NaN nominal goes out
    # over a second.
    send(info_pub, info_msg(640, 192, float("nan"), 400.0, 320.0, 96.0), 10)
    send(info_pub, info_msg(640, 192, 400.0, 400.0, 320.0, 96.0))
    time.sleep(0.5)
    send(img_pub, image(640, 192, 1.0, "yuv422"))
    for i in range(4):
        send(img_pub, image(640, 192, 2.0 + 0.1 * i), 1)
    time.sleep(1.0)
    for i in range(4):
        send(img_pub, image(320, 96, 3.0 + 0.1 * i), 1)
    time.sleep(1.0)
    send(img_pub, image(320, 96, 0.5))   # repeats of one stamp are ignored by the node, so 3 sends are safe
    time.sleep(1.0)                      # let best-effort delivery finish before this process exits
    print(json.dumps({"done": True}))


def watch(node, out: str, seconds: float) -> None:
    """Like `listen`, but keeps every diagnostics status (level, message, a few counters), bounded to 2000."""
    record: dict = {"infos": [], "diagnostics": []}

    def dump():
        _dump_json(record, out)

    def on_info(m: CameraInfo):
        record["infos"].append({"width": m.width, "height": m.height, "k": list(m.k)})
        dump()

    def on_diag(m: DiagnosticArray):
        for s in m.status:
            if "recalibrator" in s.name:
                level = int.from_bytes(s.level, "little") if isinstance(s.level, bytes) else int(s.level)
                record["diagnostics"] = (record["diagnostics"] + [{"level": level, "message": s.message,
                                                                   **{kv.key: kv.value for kv in s.values}}])[-2000:]
                dump()

    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    node.create_subscription(CameraInfo, "/camera/camera_info_calibrated", on_info, latched)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 100)
    dump()
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.1)


def stream(node, frames: int, rate: float, w: int, h: int) -> None:
    """A nominal camera_info and `frames` moving synthetic frames (turns, looped with increasing stamps)."""
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image

    from selfcal_ros.data.synthetic import generate

    seq = generate("turns", frames=min(frames, 20), seed=0, width=w, height=h)
    K = seq.K_nominal
    info_pub = node.create_publisher(CameraInfo, "/camera/camera_info", qos_profile_sensor_data)
    img_pub = node.create_publisher(Image, "/camera/image_raw", qos_profile_sensor_data)
    deadline = time.monotonic() + 30
    while img_pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.1)
    info = info_msg(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    t0 = time.monotonic()
    for i in range(frames):
        info_pub.publish(info)
        img_pub.publish(image_msg(seq.images[i % len(seq.images)], 100.0 + i / rate))
        time.sleep(max(0.0, t0 + (i + 1) / rate - time.monotonic()))
    print(json.dumps({"sent": frames}))


# -- in-process helpers (imported by the reliability tests; not used by the commands above) -------------------

def image_msg(img, t: float, encoding: str = "rgb8", frame_id: str = "cam"):
    """(H, W, C) uint8 array -> sensor_msgs/Image at stamp t (s); bgr8 swaps the channels, mono8 takes one."""
    import numpy as np
    from sensor_msgs.msg import Image

    arr = {"bgr8": lambda a: a[..., ::-1], "mono8": lambda a: a[..., :1]}.get(encoding, lambda a: a)(img)
    arr = np.ascontiguousarray(arr)
    m = Image(width=arr.shape[1], height=arr.shape[0], encoding=encoding, step=arr.shape[1] * arr.shape[2])
    m.data = arr.tobytes()
    m.header.frame_id = frame_id
    ns = int(round(t * 1e9))
    m.header.stamp.sec, m.header.stamp.nanosec = ns // 10**9, ns % 10**9
    return m


def in_process_node(context, params: dict, start: bool = True, threads: bool = False):
    """A RecalibratorNode in this process on `context`, with every CameraInfo it publishes on the calibrated
    topic recorded in node.sent (the DDS side is covered by the live tests)."""
    from rclpy.parameter import Parameter

    from selfcal_ros.node import CALIBRATED_TOPIC, RecalibratorNode

    node = RecalibratorNode(context=context, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    node.sent = []
    create = node.create_publisher

    def create_publisher(msg_type, topic, *args, **kwargs):
        pub = create(msg_type, topic, *args, **kwargs)
        if topic == CALIBRATED_TOPIC:
            publish = pub.publish
            pub.publish = lambda m: (node.sent.append(m), publish(m))[-1]
        return pub

    node.create_publisher = create_publisher
    if start:
        node.start(threads=threads)
    return node


def main() -> None:
    rclpy.init()
    node = rclpy.create_node("test_helper")
    cmd = sys.argv[1]
    if cmd == "listen":
        nominal = [float(x) for x in sys.argv[5:11]] if len(sys.argv) > 4 and sys.argv[4] == "--info" else None
        listen(node, sys.argv[2], float(sys.argv[3]), nominal)
    elif cmd == "call":
        call(node, Trigger, f"/recalibrator/{sys.argv[2]}", Trigger.Request())
    elif cmd == "param":
        from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters

        client = node.create_client(SetParameters, "/recalibrator/set_parameters")
        client.wait_for_service(timeout_sec=30)
        value = ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=int(sys.argv[3]))
        future = client.call_async(SetParameters.Request(parameters=[Parameter(name=sys.argv[2], value=value)]))
        rclpy.spin_until_future_complete(node, future, timeout_sec=60)
        r = future.result().results[0]
        print(json.dumps({"success": r.successful, "message": r.reason}))
    elif cmd == "feed":
        feed(node)
    elif cmd == "watch":
        watch(node, sys.argv[2], float(sys.argv[3]))
    elif cmd == "stream":
        stream(node, int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]))
    elif cmd == "set":          # set W H FX FY CX CY [DISTORTION_MODEL D1 D2 ...]
        w, h, *k = [float(x) for x in sys.argv[2:8]]
        msg = info_msg(int(w), int(h), *k)
        if len(sys.argv) > 8:
            msg.distortion_model, msg.d = sys.argv[8], [float(x) for x in sys.argv[9:]]
        call(node, SetCameraInfo, "/set_camera_info", SetCameraInfo.Request(camera_info=msg))
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()

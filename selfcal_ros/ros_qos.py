"""The image subscriptions' QoS: reliability that follows what the camera's publishers offer.

Why (measured, `bench/results/transport.json`, bench/NOTES.md session 11): 1242x375 rgb8 frames (1.4 MB) at 30 Hz
between two processes on this machine, Fast DDS defaults: a best-effort reader received 17 of 300, a reliable
one 300 of 300. A best-effort sample is lost whole when any of its fragments is, and nothing repairs it. But a
reliable reader does not match a best-effort writer (many camera drivers publish sensor-data QoS), so a fixed
choice loses every frame of one kind of driver. `auto` subscribes best effort (it matches every writer) and
switches to reliable once every publisher of the topic offers reliable, and back when one does not.
"""
from __future__ import annotations

from typing import Any, Callable

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

MODES = ("auto", "reliable", "best_effort")


# The reader's history: a second of 30 Hz video. Fast DDS's own threads receive and acknowledge samples into it;
# the executor only takes them, and it cannot while the calibrator's worker holds the GIL inside one GTSAM call
# (up to ~0.3-0.9 s on a 64-keyframe window at 1242x375). With 5 (sensor-data QoS) a stall of 6 frames lost the
# oldest. Measured, `bench/bench_load.py --seconds 300 --reliable` at 30 Hz 1242x375, the node running rounds,
# nothing else on the 2 cores: depth 5 lost 1315 of 9000 frames before the node (14.6 %); depth 30 lost 43 and the
# node's queue dropped 83 (1.4 % in all). Memory: at most 30 frames (42 MB of rgb8 at 1242x375) wait here.
IMAGE_HISTORY_DEPTH = 30


def image_qos(reliable: bool) -> QoSProfile:
    """Keep the last IMAGE_HISTORY_DEPTH, volatile; reliable or best effort."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=IMAGE_HISTORY_DEPTH, durability=DurabilityPolicy.VOLATILE,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT)


def publishers_all_reliable(node: Node, topic: str) -> bool | None:
    """True when every publisher of `topic` offers reliable, False when one offers best effort, None when there
    is no publisher."""
    infos = node.get_publishers_info_by_topic(topic)
    if not infos:
        return None
    return all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)


class AdaptiveSubscription:
    """A subscription of `topic` whose reliability is `mode` ("reliable", "best_effort"), or, for "auto", follows
    its publishers (`update()`, called from a timer, re-creates it when they change)."""

    def __init__(self, node: Node, msg_type: Any, topic: str, callback: Callable, mode: str = "auto"):
        if mode not in MODES:
            raise ValueError(f"image_reliability must be one of {', '.join(MODES)}, got {mode!r}")
        self.node, self.msg_type, self.topic, self.callback, self.mode = node, msg_type, topic, callback, mode
        self.reliable = mode == "reliable"
        self.sub = node.create_subscription(msg_type, topic, callback, image_qos(self.reliable))

    def update(self) -> str | None:
        """auto: match the publishers' offered reliability -> a log line when the subscription was re-created."""
        if self.mode != "auto":
            return None
        want = publishers_all_reliable(self.node, self.topic)
        if want is None or want == self.reliable:
            return None
        self.node.destroy_subscription(self.sub)
        self.reliable = want
        self.sub = self.node.create_subscription(self.msg_type, self.topic, self.callback, image_qos(want))
        return (f"{self.topic}: every publisher offers reliable, subscribing reliable (no fragment loss)" if want
                else f"{self.topic}: a publisher offers best effort only, subscribing best effort")

    @property
    def reliability(self) -> str:
        return "reliable" if self.reliable else "best_effort"

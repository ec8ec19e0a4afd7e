"""Publish a bag into the live ROS 2 graph with its original timing (what `ros2 bag play` does), sending each
message's stored CDR bytes unchanged. The only rclpy user in data/.

QoS: reliable, keep-last 100 for every topic (a receiver that keeps up gets every message); CameraInfo topics are
also transient-local, so a node started late still gets the current calibration.
"""
from __future__ import annotations

import importlib
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from selfcal_ros.data.bags import bag_damage, bag_topics, read_messages
from selfcal_ros.errors import UserError

_SLEEP_SLICE_S = 0.05          # sleep in slices so Ctrl-C and shutdown are noticed quickly


def message_class(msgtype: str) -> Any:
    """'sensor_msgs/msg/Image' -> the rclpy message class (UserError when that package is not installed)."""
    parts = msgtype.split("/")
    if len(parts) != 3:
        raise UserError(f"malformed message type {msgtype!r}")
    try:
        return getattr(importlib.import_module(f"{parts[0]}.{parts[1]}"), parts[2])
    except (ImportError, AttributeError):
        raise UserError(f"message type {msgtype} is not available in this ROS 2 installation") from None


@dataclass
class PlayOptions:
    rate: float = 1.0
    loop: bool = False
    topics: list[str] | None = None
    wait_subscribers: int = 0
    wait_topics: list[str] | None = None
    wait_timeout: float = 30.0
    stats: dict = field(default_factory=dict)


def _check(bag: Path, opts: PlayOptions) -> dict[str, str]:
    if not opts.rate > 0:
        raise UserError(f"--rate must be > 0, got {opts.rate}")
    available = bag_topics(bag)
    selected = dict(available) if not opts.topics else {}
    for t in opts.topics or []:
        if t not in available:
            raise UserError(f"topic {t} not in bag {bag} (topics: {', '.join(sorted(available)) or 'none'})")
        selected[t] = available[t]
    if not selected:
        raise UserError(f"bag {bag} has no messages to play")
    for t in opts.wait_topics or []:
        if t not in selected:
            raise UserError(f"--wait-topic {t} is not one of the played topics")
    return selected


def play(bag: str | Path, opts: PlayOptions, node_name: str = "selfcal_player") -> int:
    """Play `bag` until its end (or forever with opts.loop). Returns the number of messages published."""
    import rclpy
    from rclpy.duration import Duration
    from rclpy.executors import ExternalShutdownException
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions

    bag = Path(bag)
    selected = _check(bag, opts)                       # bad bag / topic / rate: fail before touching ROS
    classes = {t: message_class(m) for t, m in selected.items()}

    # Python's own SIGINT handling (KeyboardInterrupt) rather than rclpy's: Ctrl-C then stops us between two
    # publishes instead of invalidating the context under a publish call.
    rclpy.init(args=None, signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, signal.default_int_handler)     # also when started with SIGINT ignored (&)
    node = rclpy.create_node(node_name)
    sent = 0
    try:
        pubs = {}
        for topic, cls in classes.items():
            durable = selected[topic] == "sensor_msgs/msg/CameraInfo"
            qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL if durable else DurabilityPolicy.VOLATILE)
            pubs[topic] = node.create_publisher(cls, topic, qos)
        if opts.wait_subscribers > 0:
            _wait_for_subscribers(pubs, opts)
        damage = bag_damage(bag)
        if damage:
            print(f"warning: {damage}", file=sys.stderr, flush=True)
        print(f"playing {len(pubs)} topic(s) from {bag} at rate {opts.rate:g}{' (loop)' if opts.loop else ''}",
              file=sys.stderr, flush=True)
        while True:
            start_wall = None
            first_ns = None
            for topic, _, t_ns, raw in read_messages(bag, list(selected)):
                if start_wall is None:
                    start_wall, first_ns = time.monotonic(), t_ns
                due = start_wall + (t_ns - first_ns) * 1e-9 / opts.rate
                while True:
                    left = due - time.monotonic()
                    if left <= 0:
                        break
                    if not rclpy.ok():
                        return sent
                    time.sleep(min(left, _SLEEP_SLICE_S))
                if not rclpy.ok():                          # shut down from outside
                    return sent
                pubs[topic].publish(raw)                    # bytes: published as the serialized message, unchanged
                sent += 1
            if not opts.loop or start_wall is None:
                break
        # Reliable delivery of the last messages before the process (and its DDS writers) goes away.
        for pub in pubs.values():
            pub.wait_for_all_acked(Duration(seconds=5))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        opts.stats["sent"] = sent
        node.destroy_node()
        rclpy.try_shutdown()
    return sent


def _wait_for_subscribers(pubs: dict, opts: PlayOptions) -> None:
    """Block until each waited-for topic has >= opts.wait_subscribers matched subscriptions (UserError on timeout)."""
    import rclpy

    topics = opts.wait_topics or list(pubs)
    deadline = time.monotonic() + opts.wait_timeout
    while True:
        missing = [t for t in topics if pubs[t].get_subscription_count() < opts.wait_subscribers]
        if not missing:
            return
        if not rclpy.ok():
            raise KeyboardInterrupt
        if time.monotonic() > deadline:
            raise UserError(f"no {opts.wait_subscribers} subscriber(s) on {', '.join(missing)} after "
                            f"{opts.wait_timeout:g} s")
        time.sleep(_SLEEP_SLICE_S)



"""`selfcal play`: a subscriber in another process receives every message, byte-identical, in order; Ctrl-C is
a clean exit."""
from __future__ import annotations

import pickle
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from conftest import BIN, wait_for
from selfcal_ros.data.bags import read_messages
from selfcal_ros.data.synthetic import generate, write_bag

RECEIVER = r'''
import pickle, sys, time
import rclpy
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image
out, expected = sys.argv[1], int(sys.argv[2])
rclpy.init()
node = rclpy.create_node("play_test_receiver")
got = []
qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE)
for topic, cls in (("/camera/image_raw", Image), ("/camera/camera_info", CameraInfo),
                   ("/ground_truth/camera_info", CameraInfo)):
    node.create_subscription(cls, topic, lambda m, t=topic: got.append((t, bytes(m))), qos, raw=True)
deadline = time.monotonic() + 60
while len(got) < expected and time.monotonic() < deadline:
    rclpy.spin_once(node, timeout_sec=0.1)
with open(out + ".tmp", "wb") as f:
    pickle.dump(got, f)
import os; os.replace(out + ".tmp", out)
node.destroy_node()
rclpy.try_shutdown()
'''


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory) -> Path:
    seq = generate("turns", frames=8, seed=2, width=48, height=24)
    return write_bag(seq, tmp_path_factory.mktemp("play") / "seq.mcap")


def _same_payload(received: bytes, stored: bytes) -> bool:
    """Fast DDS pads every serialized payload to a multiple of 4 bytes on the wire (ros2 bag play's output looks
    the same); beyond those <= 3 zero bytes the received message must equal the stored one exactly."""
    pad = received[len(stored):]
    return received[:len(stored)] == stored and len(pad) < 4 and pad == bytes(len(pad)) and len(received) % 4 == 0


def test_subscriber_receives_every_message_byte_identical_in_order(small_bag, ros_env, tmp_path):
    stored = [(topic, raw) for topic, _, _, raw in read_messages(small_bag)]
    assert len(stored) == 24
    out = tmp_path / "got.pkl"
    script = tmp_path / "receiver.py"
    script.write_text(RECEIVER)
    receiver = subprocess.Popen([sys.executable, str(script), str(out), str(len(stored))], env=ros_env)
    try:
        player = subprocess.run([str(BIN / "selfcal"), "play", str(small_bag), "--rate", "4",
                                 "--wait-subscribers", "1", "--wait-timeout", "40"],
                                env=ros_env, capture_output=True, text=True, timeout=90)
        assert player.returncode == 0, player.stderr
        assert "played 24 messages" in player.stderr
        wait_for(out.exists, timeout=60, what="the receiver's results")
    finally:
        receiver.wait(timeout=30) if out.exists() else receiver.kill()
    got = pickle.loads(out.read_bytes())
    assert len(got) == len(stored)
    for topic in {t for t, _ in stored}:
        rx = [raw for t, raw in got if t == topic]
        tx = [raw for t, raw in stored if t == topic]
        assert len(rx) == len(tx) == 8
        assert all(_same_payload(a, b) for a, b in zip(rx, tx)), topic      # same bytes, same order
        # Order is really checked: the messages of one topic all differ (stamps, images).
        assert len(set(tx)) == len(tx)


def test_ctrl_c_exits_cleanly(small_bag, ros_env):
    p = subprocess.Popen([str(BIN / "selfcal"), "play", str(small_bag), "--loop"], env=ros_env,
                         stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(p.stderr), daemon=True)   # stderr lines as they come
    reader.start()
    try:
        # Printed once the publishers exist and playback has started.
        wait_for(lambda: any(x.startswith("playing 3 topic(s)") for x in lines) or p.poll() is not None,
                 timeout=60, what="playback to start")
        assert p.poll() is None, "".join(lines)
        p.send_signal(signal.SIGINT)
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    reader.join(timeout=10)
    out = "".join(lines)
    assert p.returncode == 0, out
    assert "Traceback" not in out and "played" in out

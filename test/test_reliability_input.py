"""Reliability, input rows (RELIABILITY.md): bad or odd images and camera_info through the node's own ingest path.

In-process and synchronous (node.start(threads=False), then `session.ingest_pending()` / `session.worker_step()`), so each case is
deterministic and fast; test_node_services.py::test_bad_input_is_logged_and_survived is the live ROS check of
this group. Every test asserts the node's outcome: what reached the calibrator, what was published, what was
logged (one line, no traceback)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from ros_helper import image_msg, in_process_node, info_msg  # noqa: E402
from test_node_services import tiny_model  # noqa: E402,F401  (fixture)

from selfcal_ros.data.synthetic import generate  # noqa: E402

W, H = 320, 96
NOMINAL = (W, H, 190.0, 188.0, 160.0, 48.0)


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    """12 moving synthetic frames (turns, ~1.5 px of motion per frame at the 64x64 net size)."""
    return generate("turns", frames=12, seed=0, width=W, height=H).images


@pytest.fixture
def node(ros_ctx, tiny_model, tmp_path):  # noqa: F811
    n = in_process_node(ros_ctx, {"model_path": str(tiny_model), "device": "cpu", "net_width": 64, "net_height": 64,
                                  "calibration_file": str(tmp_path / "cal.yaml"), "queue_size": 1000})
    yield n
    n.destroy_node()


def feed(node, msgs) -> None:
    for m in msgs:
        node._on_image(m)
    node.session.ingest_pending()


def logged(node, text: str) -> list[str]:
    lines = [t for _, t in node.session.log.recent if text in t]
    assert all("\n" not in t and "Traceback" not in t for t in lines)
    return lines


def published_fx(node) -> list[float]:
    return [m.k[0] for m in node.sent]


def start_nominal(node, frames, n: int = 6, t0: float = 1.0) -> None:
    node._on_info(info_msg(*NOMINAL))
    feed(node, [image_msg(frames[i], t0 + 0.1 * i) for i in range(n)])


def test_unsupported_and_changing_encodings(node, frames):
    start_nominal(node, frames, 2)
    seen = node.session.calibrator.frames_seen
    yuv = image_msg(frames[2], 2.0)
    yuv.encoding = "yuv422"
    feed(node, [yuv, image_msg(frames[3], 2.1, "bgr8"), image_msg(frames[4], 2.2, "mono8"),
                image_msg(frames[5], 2.3, "rgb8")])
    assert node.session.decode_errors == 1
    assert len(logged(node, "unsupported image encoding 'yuv422'")) == 1
    assert node.session.calibrator.frames_seen == seen + 3          # bgr8, mono8, rgb8 all used
    assert logged(node, "image encoding changed rgb8 -> bgr8") and logged(node, "image encoding changed bgr8 -> mono8")
    assert node.session.published.fx == NOMINAL[2]


def test_size_changes_rescale_k_and_other_aspect_is_flagged(node, frames):
    import cv2

    start_nominal(node, frames, 2)
    feed(node, [image_msg(cv2.resize(frames[2], (2 * W, 2 * H)), 2.0)])
    assert published_fx(node)[-1] == pytest.approx(2 * NOMINAL[2])   # K follows the image size
    assert logged(node, f"image size changed {W}x{H} -> {2 * W}x{2 * H}")
    assert not logged(node, "aspect ratio")
    feed(node, [image_msg(cv2.resize(frames[3], (W, 3 * H)), 3.0)])
    assert (node.sent[-1].width, node.sent[-1].height) == (W, 3 * H)
    assert len(logged(node, "have another aspect ratio than the nominal")) == 1


def test_empty_zero_size_and_truncated_images(node, frames):
    from sensor_msgs.msg import CompressedImage

    start_nominal(node, frames, 2)
    seen = node.session.calibrator.frames_seen
    zero_w = image_msg(frames[2], 2.0)
    zero_w.width, zero_w.step, zero_w.data = 0, 0, b""
    zero_h = image_msg(frames[2], 2.1)
    zero_h.height = 0
    short = image_msg(frames[2], 2.2)
    short.data = bytes(short.data)[: len(short.data) // 2]
    narrow = image_msg(frames[2], 2.3)
    narrow.step = W                                         # fewer bytes per row than W rgb8 pixels
    feed(node, [zero_w, zero_h, short, narrow])
    for fmt, data in (("jpeg", b""), ("jpeg", b"\xff\xd8 not a jpeg"), ("16UC1; compressedDepth", b"x")):
        node._on_compressed(CompressedImage(format=fmt, data=data))
    node.session.ingest_pending()
    assert node.session.decode_errors == 7 and node.session.calibrator.frames_seen == seen
    assert logged(node, "empty rgb8 image (0x96)") and logged(node, "do not hold")
    assert logged(node, "cannot decode compressed image") and logged(node, "depth images are not camera images")
    assert node.session.published.fx == NOMINAL[2] and node.session.frame_errors == 0


@pytest.mark.parametrize("k, p, why", [
    ([float("nan"), 0, 160, 0, 188, 48, 0, 0, 1], None, "must be finite"),
    ([float("inf"), 0, 160, 0, 188, 48, 0, 0, 1], None, "must be finite"),
    ([0.0] * 9, [0.0] * 12, "neither a valid K"),
    ([-190, 0, 160, 0, 188, 48, 0, 0, 1], None, "focal lengths must be > 0"),
])
def test_bad_nominal_camera_info_is_ignored(node, frames, k, p, why):
    bad = info_msg(*NOMINAL)
    bad.k = [float(x) for x in k]
    if p is not None:
        bad.p = [float(x) for x in p]
    node._on_info(bad)
    assert node.session.published is None and node.session.nominal is None     # nothing wrong is ever published
    feed(node, [image_msg(frames[0], 1.0)])
    assert node.session.calibrator is None and logged(node, "waiting for /camera/camera_info")
    start_nominal(node, frames, 2, t0=2.0)                     # a valid nominal afterwards is used
    node._on_info(bad)                                         # and a bad one later does not replace it
    assert published_fx(node) == [NOMINAL[2]] and node.session.nominal.fx == NOMINAL[2]
    assert len(logged(node, "ignoring nominal camera_info")) == 1 and logged(node, why)


def test_zero_k_with_valid_p_uses_p(node):
    info = info_msg(*NOMINAL)
    info.k = [0.0] * 9
    node._on_info(info)
    assert node.session.published.fx == NOMINAL[2] and node.session.published.cy == NOMINAL[5]


def test_timestamps_duplicate_backwards_and_jump(node, frames):
    start_nominal(node, frames, 6)
    cal = node.session.calibrator
    kf, buf = cal.keyframes, len(cal.buffer)
    feed(node, [image_msg(frames[7], 1.5)])                    # a repeated stamp: ignored
    assert (cal.keyframes, len(cal.buffer)) == (kf, buf)
    feed(node, [image_msg(frames[6], 0.5)])                    # backwards (a bag loop): the buffer restarts
    assert len(cal.buffer) == 0 and len(logged(node, "timestamp went backwards")) == 1
    feed(node, [image_msg(frames[i], 0.6 + 0.1 * i) for i in range(3)])
    feed(node, [image_msg(frames[6], 0.05)])                   # loops again within a minute: not logged again
    assert len(logged(node, "timestamp went backwards")) == 1
    # a jump forward (a gap in the stream): no triplet spans it
    feed(node, [image_msg(frames[i], 0.1 + 0.1 * i) for i in range(4)] +
         [image_msg(frames[4 + i], 1000.0 + 0.1 * i) for i in range(5)])
    assert len(cal.buffer) > 0
    for t in cal.buffer.triplets:
        s = [f.stamp for f in t.frames]
        assert max(np.diff(s)) <= cal.config.max_time_gap_s
    assert published_fx(node) == [NOMINAL[2]] and node.session.frame_errors == 0


def test_black_saturated_and_frozen_frames_never_become_keyframes(node, frames):
    start_nominal(node, frames, 3)
    cal = node.session.calibrator
    black = np.zeros_like(frames[0])
    white = np.full_like(frames[0], 255)
    glare = frames[3].copy()
    glare[:, : int(0.95 * W)] = 255                            # 95 % clipped: sun straight into the lens
    feed(node, [image_msg(black, 1.3), image_msg(white, 1.4), image_msg(glare, 1.5)])
    assert node.session.rejected == 3 and cal.frames_seen == 3
    assert logged(node, "blank frame") and logged(node, "over/under-exposed frame")
    kf = cal.keyframes
    feed(node, [image_msg(frames[3], 1.6)] + [image_msg(frames[3], 1.7 + 0.1 * i) for i in range(30)])  # frozen
    assert cal.keyframes == kf + 1                             # the first copy moved; its 30 repeats did not
    for t in cal.buffer.triplets:                              # no blank image inside any triplet
        assert all(float(f.image.std()) > 0.02 for f in t.frames)


def test_stationary_vehicle_for_minutes_holds_k_and_stays_bounded(node, frames):
    start_nominal(node, frames, 10)
    cal = node.session.calibrator
    assert all(node.session.worker_step() for _ in range(3))
    rng = np.random.default_rng(0)
    noisy = [np.clip(frames[9] + rng.normal(0, 2.0, frames[9].shape), 0, 255).astype(np.uint8) for _ in range(60)]
    # three minutes at 30 Hz of one view plus sensor noise, the worker given a chance every second
    t, sent = 2.0, None
    for second in range(180):
        for i in range(30):
            t += 1 / 30
            node._on_image(image_msg(noisy[(30 * second + i) % 60], t))
        node.session.ingest_pending()
        node.session.worker_step()
        if second == 10:
            sent, rounds = len(node.sent), cal.rounds
    assert cal.frames_seen == 10 + 180 * 30
    assert cal.keyframes == 10                                 # sensor noise is not motion
    assert rounds <= 3 + node.params["idle_rounds"] and cal.rounds == rounds   # rounds stop on an unchanged buffer
    assert len(node.sent) == sent                              # nothing published for the last 170 s
    assert len(cal.buffer) <= node.params["buffer_size"] and node.session.queue.peak <= node.session.queue.size
    level, message, values = node.diagnostics_values()
    assert "no motion for 18" in message and float(values["seconds_since_keyframe"]) > 170
    assert node.session.frame_errors == 0 and node.session.rejected == 0


def test_a_flood_of_distinct_bad_messages_keeps_the_log_and_memory_bounded(node, frames):
    start_nominal(node, frames, 1)
    for i in range(300):
        m = image_msg(frames[1], 2.0 + i)
        m.encoding = "yuv" + chr(97 + i % 26) + chr(97 + i // 26)   # 300 distinct unsupported encodings
        node._on_image(m)
    node.session.ingest_pending()
    assert node.session.decode_errors == 300 and len(node.session.log.seen) <= 64
    assert len(node.session.log.recent) <= node.session.log.recent.maxlen


def test_an_unexpected_error_on_one_frame_skips_only_that_frame(node, frames, monkeypatch):
    start_nominal(node, frames, 2)
    cal = node.session.calibrator
    add = cal.add_frame
    calls = {"n": 0}

    def once(*a, **k):
        calls["n"] += 1
        if calls["n"] == 1:
            raise ValueError("bug on this frame")
        return add(*a, **k)

    monkeypatch.setattr(cal, "add_frame", once)
    feed(node, [image_msg(frames[2 + i], 2.0 + 0.1 * i) for i in range(3)])
    assert node.session.frame_errors == 1 and cal.frames_seen == 4
    assert [lv for lv, t in node.session.log.recent if "bug on this frame" in t] == ["error"]
    assert not node.session.supervisor.faults and node.session.published.fx == NOMINAL[2]

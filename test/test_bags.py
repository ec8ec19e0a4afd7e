"""Bag I/O: every image encoding decodes right, round trips in mcap and sqlite3, bad bags give one clear line."""
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from conftest import run_cli
from selfcal_ros.data import bags
from selfcal_ros.data.camerainfo import camera_info_dict
from selfcal_ros.errors import UserError

RNG = np.random.default_rng(0)
RGB = RNG.integers(0, 256, (6, 10, 3), dtype=np.uint8)


def _msg(arr: np.ndarray, encoding: str, big: bool = False, pad: int = 3) -> SimpleNamespace:
    """A duck-typed sensor_msgs/Image holding `arr` (H, W[, C]) with `pad` bytes of row padding."""
    a = np.asarray(arr)
    if a.dtype == np.uint16:
        a = a.astype(">u2" if big else "<u2")
    rows = a.reshape(a.shape[0], -1).view(np.uint8)
    padded = np.concatenate([rows, np.full((rows.shape[0], pad), 0xAB, np.uint8)], axis=1)
    return SimpleNamespace(height=a.shape[0], width=a.shape[1], encoding=encoding, is_bigendian=int(big),
                           step=padded.shape[1], data=padded.tobytes())


def _mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    """Bayer mosaic of an RGB image: pattern like 'rggb' gives the 2x2 cell [[R, G], [G, B]]."""
    ch = {"r": 0, "g": 1, "b": 2}
    out = np.zeros(rgb.shape[:2], rgb.dtype)
    for k, (dy, dx) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
        out[dy::2, dx::2] = rgb[dy::2, dx::2, ch[pattern[k]]]
    return out


@pytest.mark.parametrize("encoding, make", [
    ("rgb8", lambda x: x), ("bgr8", lambda x: x[..., ::-1]), ("8UC3", lambda x: x[..., ::-1]),
    ("rgba8", lambda x: np.dstack([x, np.full(x.shape[:2], 7, np.uint8)])),
    ("bgra8", lambda x: np.dstack([x[..., ::-1], np.full(x.shape[:2], 7, np.uint8)])),
])
def test_decode_colour_8bit(encoding, make):
    np.testing.assert_array_equal(bags.decode_image(_msg(make(RGB), encoding)), RGB)


@pytest.mark.parametrize("big", [False, True])
def test_decode_16bit_keeps_top_byte_in_either_byte_order(big):
    rgb16 = RGB.astype(np.uint16) * 257 + 3
    np.testing.assert_array_equal(bags.decode_image(_msg(rgb16, "rgb16", big)), RGB)
    np.testing.assert_array_equal(bags.decode_image(_msg(rgb16[..., ::-1], "bgr16", big)), RGB)
    grey = RGB[..., 1]
    for enc in ("mono16", "16UC1"):
        out = bags.decode_image(_msg(grey.astype(np.uint16) * 256 + 200, enc, big))
        np.testing.assert_array_equal(out, np.repeat(grey[..., None], 3, axis=2))


def test_decode_mono8():
    grey = RGB[..., 0]
    np.testing.assert_array_equal(bags.decode_image(_msg(grey, "mono8")), np.dstack([grey] * 3))


@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
@pytest.mark.parametrize("bits", [8, 16])
def test_decode_bayer_recovers_colours(pattern, bits):
    # A flat-colour image: demosaicing must return that colour away from the border, whatever the pattern.
    colour = np.array([200, 90, 30], np.uint8)
    flat = np.tile(colour, (8, 12, 1))
    raw = _mosaic(flat, pattern)
    if bits == 16:
        raw = raw.astype(np.uint16) * 256
    out = bags.decode_image(_msg(raw, f"bayer_{pattern}{bits}", pad=0))
    np.testing.assert_allclose(out[2:-2, 2:-2].reshape(-1, 3).mean(0), colour, atol=2)


def test_decode_compressed_jpeg_png_and_rclpy_message():
    smooth = cv2.resize(RGB, (80, 48), interpolation=cv2.INTER_CUBIC)
    for ext, tol in ((".png", 0), (".jpg", 12)):
        ok, buf = cv2.imencode(ext, cv2.cvtColor(smooth, cv2.COLOR_RGB2BGR))
        out = bags.decode_compressed(SimpleNamespace(format=ext[1:], data=buf.tobytes()))
        assert np.abs(out.astype(int) - smooth).mean() <= tol
    from sensor_msgs.msg import Image            # the node hands rclpy messages to the same decoder

    m = Image(height=6, width=10, encoding="bgr8", step=30, data=RGB[..., ::-1].tobytes())
    np.testing.assert_array_equal(bags.decode_image(m), RGB)


@pytest.mark.parametrize("msg, words", [
    (SimpleNamespace(height=2, width=2, encoding="yuv422", is_bigendian=0, step=4, data=bytes(8)), "unsupported"),
    (SimpleNamespace(height=4, width=4, encoding="rgb8", is_bigendian=0, step=12, data=bytes(20)), "do not hold"),
    (SimpleNamespace(height=0, width=4, encoding="rgb8", is_bigendian=0, step=12, data=b""), "empty"),
])
def test_decode_bad_images_raise_user_error(msg, words):
    with pytest.raises(UserError, match=words):
        bags.decode_image(msg)
    with pytest.raises(UserError, match="cannot decode"):
        bags.decode_compressed(SimpleNamespace(format="jpeg", data=b"not a jpeg"))


def _images(n: int = 3) -> list[tuple[int, np.ndarray]]:
    return [(1_000_000_000 + i * 100_000_000, np.roll(RGB, i, axis=1)) for i in range(n)]


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_round_trip(tmp_path, storage):
    info = camera_info_dict(np.array([[5.0, 0, 4.5], [0, 5.0, 2.5], [0, 0, 1]]), 10, 6)
    truth = camera_info_dict(np.array([[5.5, 0, 4.5], [0, 5.5, 2.5], [0, 0, 1]]), 10, 6)
    bag = bags.write_sequence_bag(tmp_path / "b", _images(), info, truth, storage=storage, frame_id="cam")
    frames = list(bags.read_frames(bag))
    assert [f.stamp_ns for f in frames] == [s for s, _ in _images()]
    assert all(np.array_equal(f.image, im) and f.frame_id == "cam" for f, (_, im) in zip(frames, _images()))
    assert bags.read_camera_info(bag) == {**info, "frame_id": "cam"}
    assert bags.read_camera_info(bag, bags.TRUTH_TOPIC)["k"][0] == 5.5
    assert bags.read_camera_info(bag, "/no/such/topic") is None
    grey = bags.write_sequence_bag(tmp_path / "g", _images(), info, None, storage=storage, encoding="mono8")
    f0 = next(bags.read_frames(grey))
    assert f0.encoding == "mono8" and np.array_equal(f0.image[..., 0], cv2.cvtColor(RGB, cv2.COLOR_RGB2GRAY))
    assert bags.TRUTH_TOPIC not in bags.bag_topics(grey)
    comp = bags.write_sequence_bag(tmp_path / "c", _images(), info, None, storage=storage, compression="png")
    frames = list(bags.read_frames(comp))                    # default topic absent -> the compressed one
    assert len(frames) == 3 and np.array_equal(frames[2].image, _images()[2][1])


def _good_bag(tmp_path: Path) -> Path:
    info = camera_info_dict(np.eye(3), 10, 6)
    return bags.write_sequence_bag(tmp_path / "good", _images(5), info, info)


def test_bad_bags_give_one_clear_user_error(tmp_path):
    with pytest.raises(UserError, match="not found"):
        list(bags.read_frames(tmp_path / "missing.mcap"))
    good = _good_bag(tmp_path)
    with pytest.raises(UserError, match="topic /nope not in bag"):
        list(bags.read_frames(good, "/nope"))
    with pytest.raises(UserError, match="not images"):
        list(bags.read_frames(good, bags.INFO_TOPIC))
    # A storage file cut before its first complete message, garbage storage file, garbage metadata. (A file cut
    # later is read as far as it goes: test_a_bag_cut_mid_chunk_...)
    data = (good / "good.mcap").read_bytes()
    for name, content in (("trunc", data[:40]), ("garbage", b"\x00" * 500)):
        d = tmp_path / name
        d.mkdir()
        (d / "x.mcap").write_bytes(content)
        with pytest.raises(UserError):
            list(bags.read_frames(d))
    meta = tmp_path / "meta"
    meta.mkdir()
    (meta / "metadata.yaml").write_text("{{{ not yaml")
    with pytest.raises(UserError, match="cannot read bag"):
        list(bags.read_frames(meta))
    with pytest.raises(UserError, match="exists"):
        bags.write_sequence_bag(good, _images(1), camera_info_dict(np.eye(3), 10, 6), None)


def test_cli_reports_corrupt_bag_in_one_line(tmp_path):
    good = _good_bag(tmp_path)
    mcap = good / "good.mcap"
    mcap.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 300)             # a header, then nothing readable
    for args in (("play", str(good)), ("play", str(tmp_path / "missing")), ("play", str(good), "--rate", "0")):
        r = run_cli(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def _cut_mid_chunk(bag: Path) -> tuple[int, int]:
    """Cut the bag's .mcap in the middle of its chunk number len // 2, as a power loss would (summary, footer and
    the rest gone) -> (image messages in the chunks before the cut, image messages recorded)."""
    import io

    from mcap.exceptions import EndOfFile
    from mcap.reader import make_reader
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    mcap = next(bag.glob("*.mcap"))
    with open(mcap, "rb") as f:
        summary = make_reader(f).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    image_channel = next(i for i, c in summary.channels.items() if c.topic == bags.IMAGE_TOPIC)
    cut = chunks[len(chunks) // 2]
    data = mcap.read_bytes()
    # the image messages of the chunks before the cut chunk: mcap's stream reader over the file up to it
    records = StreamReader(io.BytesIO(data[: cut.chunk_start_offset]), emit_chunks=False).records
    before = 0
    try:
        for rec in records:
            before += isinstance(rec, Message) and rec.channel_id == image_channel
    except EndOfFile:
        pass
    mcap.write_bytes(data[: cut.chunk_start_offset + cut.chunk_length // 2])
    return before, summary.statistics.channel_message_counts[image_channel]


def test_a_bag_cut_mid_chunk_is_read_up_to_the_cut_with_one_warning(tmp_path):
    """An mcap cut mid-chunk (a power loss while recording): rosbags refuses it whole ("File end magic is
    invalid"); read_frames gives the frames of the complete chunks, the first ones of the intact bag; bag_damage
    says how many were lost against metadata.yaml; `selfcal replay` runs on it and warns once."""
    import json

    from selfcal_ros.data.synthetic import generate, write_bag

    seq = generate("turns", 40, 0, 320, 96, nominal_error=0.1)
    intact = write_bag(seq, tmp_path / "intact.mcap")
    frames = [f.image for f in bags.read_frames(intact)]
    cut = write_bag(seq, tmp_path / "cut.mcap")
    before, recorded = _cut_mid_chunk(cut)
    assert recorded == 40 and 0 < before < 40
    with pytest.raises(Exception, match="magic"):
        from rosbags.rosbag2 import Reader
        Reader(cut).open()
    got = list(bags.read_frames(cut))
    assert len(got) == before
    assert all(np.array_equal(g.image, f) for g, f in zip(got, frames))
    assert bags.read_camera_info(cut) is not None            # written first: before the cut
    note = bags.bag_damage(cut)
    assert note is not None and f"read {before} {bags.IMAGE_TOPIC} messages" in note
    assert f"{40 - before} of 40 lost" in note, note
    assert bags.bag_damage(intact) is None
    out = run_cli("replay", str(cut), "--report", str(tmp_path / "r.json"), "-q", "--device", "cpu")
    assert out.returncode == 0, out.stderr[-2000:]
    warnings = [line for line in out.stderr.splitlines() if line.startswith("warning: ")]
    assert len(warnings) == 1 and f"{40 - before} of 40 lost" in warnings[0], out.stderr
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["frames"] == before and r["damage"] == warnings[0][len("warning: "):]

"""ROS 2 bag I/O with rosbags (no rclpy): write image + CameraInfo sequences, read frames and camera info back,
decode every image encoding the node accepts. mcap (default) and sqlite3 storage.

A bag is a rosbag2 directory (metadata.yaml + one storage file), as `ros2 bag record -o OUT.mcap` makes; readers
also accept a bare .mcap / .db3 file, or a directory holding just one. Every failure caused by the input (missing,
truncated, corrupt bag, unknown topic, unsupported encoding) is a UserError with one line.
"""
from __future__ import annotations

import shutil
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable, Iterator

import cv2
import numpy as np

from selfcal_ros.data.mcap_recovery import RecoveredMcap, damage_note, mcap_file
from selfcal_ros.errors import UserError

IMAGE_TOPIC = "/camera/image_raw"
COMPRESSED_TOPIC = "/camera/image_raw/compressed"
INFO_TOPIC = "/camera/camera_info"
TRUTH_TOPIC = "/ground_truth/camera_info"
IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
STORAGES = ("mcap", "sqlite3")


@dataclass
class BagFrame:
    """One decoded image. stamp: header stamp in seconds (stamp_ns: the same, exact); image: (H, W, 3) uint8 RGB."""
    stamp: float
    image: np.ndarray
    frame_id: str
    encoding: str
    stamp_ns: int = 0


@lru_cache(maxsize=1)
def typestore() -> Any:
    """The ROS 2 Kilted message definitions rosbags (de)serialises with."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_KILTED)


# ---------------------------------------------------------------------------------------------- image decoding

# ROS bayer pattern -> OpenCV conversion code (OpenCV names the pattern by the second row's first two pixels).
_BAYER = {"rggb": cv2.COLOR_BayerBG2RGB, "bggr": cv2.COLOR_BayerRG2RGB,
          "gbrg": cv2.COLOR_BayerGR2RGB, "grbg": cv2.COLOR_BayerGB2RGB}
# encoding -> (channels, bytes per channel)
_LAYOUT = {"rgb8": (3, 1), "bgr8": (3, 1), "rgba8": (4, 1), "bgra8": (4, 1), "mono8": (1, 1), "8UC1": (1, 1),
           "8UC3": (3, 1), "8UC4": (4, 1), "mono16": (1, 2), "16UC1": (1, 2), "rgb16": (3, 2), "bgr16": (3, 2),
           "rgba16": (4, 2), "bgra16": (4, 2), "16UC3": (3, 2)}
for _p in _BAYER:
    _LAYOUT[f"bayer_{_p}8"] = (1, 1)
    _LAYOUT[f"bayer_{_p}16"] = (1, 2)
SUPPORTED_ENCODINGS = tuple(_LAYOUT)


def _to_rgb(arr: np.ndarray, encoding: str) -> np.ndarray:
    """(H, W, C) uint8 in `encoding`'s channel order -> (H, W, 3) uint8 RGB."""
    if encoding.startswith("bayer_"):
        return cv2.cvtColor(arr[..., 0], _BAYER[encoding[6:10]])
    c = arr.shape[2]
    if c == 1:
        return np.repeat(arr, 3, axis=2)
    bgr_order = encoding.startswith("bgr") or encoding in ("8UC3", "8UC4", "16UC3")   # cv_bridge: 8UC3 = BGR
    if c == 4:
        return cv2.cvtColor(arr, cv2.COLOR_BGRA2RGB if bgr_order else cv2.COLOR_RGBA2RGB)
    return arr[..., ::-1].copy() if bgr_order else np.ascontiguousarray(arr)


def decode_image(msg: Any) -> np.ndarray:
    """sensor_msgs/Image (rosbags or rclpy message, or anything with the same fields) -> (H, W, 3) uint8 RGB.

    16-bit encodings keep their top 8 bits (a fixed mapping, so brightness never changes from frame to frame)."""
    encoding = str(msg.encoding)
    if encoding not in _LAYOUT:
        raise UserError(f"unsupported image encoding {encoding!r} (supported: {', '.join(SUPPORTED_ENCODINGS)})")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    channels, nbytes = _LAYOUT[encoding]
    if h <= 0 or w <= 0:
        raise UserError(f"empty {encoding} image ({w}x{h})")
    row = w * channels * nbytes
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if step < row or data.size < step * (h - 1) + row:
        raise UserError(f"{encoding} image {w}x{h}: {data.size} bytes with step {step} do not hold {h} rows of "
                        f"{row} bytes")
    if data.size < step * h:                                     # last row may be unpadded
        data = np.concatenate([data, np.zeros(step * h - data.size, np.uint8)])
    rows = data[:step * h].reshape(h, step)[:, :row]
    if nbytes == 2:
        dtype = ">u2" if int(msg.is_bigendian) else "<u2"
        arr = (np.ascontiguousarray(rows).view(dtype).reshape(h, w, channels) >> 8).astype(np.uint8)
    else:
        arr = rows.reshape(h, w, channels)
    return _to_rgb(arr, encoding)


def decode_compressed(msg: Any) -> np.ndarray:
    """sensor_msgs/CompressedImage (jpeg / png) -> (H, W, 3) uint8 RGB."""
    fmt = str(getattr(msg, "format", ""))
    if "compressedDepth" in fmt:
        raise UserError(f"unsupported compressed format {fmt!r} (depth images are not camera images)")
    buf = np.frombuffer(msg.data, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if img is None:
        raise UserError(f"cannot decode compressed image (format {fmt!r}, {buf.size} bytes): not a jpeg or png")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 2:
        return np.repeat(img[..., None], 3, axis=2)
    return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)


# ---------------------------------------------------------------------------------------------- reading

def _resolve(path: Path) -> Path:
    if path.is_dir() and not (path / "metadata.yaml").exists():
        files = [p for p in path.iterdir() if p.suffix in (".mcap", ".db3")]
        if len(files) == 1:
            return files[0]
        raise UserError(f"{path}: not a rosbag2 bag (no metadata.yaml and {len(files)} .mcap/.db3 files)")
    return path


@contextmanager
def open_bag(path: str | Path) -> Iterator[Any]:
    """A rosbags Reader on `path`, opened; any failure to open it becomes a UserError."""
    from rosbags.rosbag2 import Reader

    p = Path(path)
    if not p.exists():
        raise UserError(f"bag not found: {p}")
    try:
        reader = Reader(_resolve(p))
        reader.open()
    except UserError:
        raise
    except Exception as e:  # rosbags raises many types for corrupt input (ReaderError, struct, yaml, sqlite...)
        reader = _recovered(p)
        if reader is None:
            raise UserError(f"cannot read bag {p}: {type(e).__name__}: {e}".splitlines()[0]) from None
    try:
        yield reader
    finally:
        try:
            reader.close()
        except Exception:
            pass


def _recovered(path: Path) -> RecoveredMcap | None:
    """The readable part of a cut mcap bag (mcap_recovery), or None when it is no mcap or nothing is readable."""
    file = mcap_file(path)
    if file is None:
        return None
    try:
        return RecoveredMcap(file)
    except Exception:
        return None


def bag_damage(path: str | Path, topic: str = IMAGE_TOPIC) -> str | None:
    """One line saying that the bag was cut mid-file and how many `topic` messages were lost, or None for an
    intact bag. For replay and play to warn once; reading such a bag otherwise goes on silently."""
    with open_bag(path) as reader:
        if isinstance(reader, RecoveredMcap):
            topics = {c.topic for c in reader.connections}
            if topic == IMAGE_TOPIC and topic not in topics and COMPRESSED_TOPIC in topics:
                topic = COMPRESSED_TOPIC
            return damage_note(Path(path), reader, topic)
    return None


def _iter_raw(reader: Any, connections: list, path: str | Path) -> Iterator[tuple[Any, int, bytes]]:
    """reader.messages with corrupt-data errors turned into UserError (consumer exceptions are not caught here)."""
    it = reader.messages(connections=connections)
    while True:
        try:
            item = next(it)
        except StopIteration:
            return
        except Exception as e:
            raise UserError(f"bag {path} is corrupt or truncated: {type(e).__name__}: {e}".splitlines()[0]) from None
        yield item


def _deserialize(raw: bytes, msgtype: str, path: str | Path) -> Any:
    try:
        return typestore().deserialize_cdr(raw, msgtype)
    except Exception as e:
        raise UserError(f"bag {path}: cannot decode a {msgtype} message: {type(e).__name__}: {e}".splitlines()[0]) \
            from None


def bag_topics(path: str | Path) -> dict[str, str]:
    """{topic: message type} of a bag."""
    with open_bag(path) as reader:
        return {c.topic: c.msgtype for c in reader.connections}


def _connections(reader: Any, topic: str, path: str | Path) -> list:
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        topics = ", ".join(sorted({c.topic for c in reader.connections})) or "none"
        raise UserError(f"topic {topic} not in bag {path} (topics: {topics})")
    return conns


def read_messages(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[tuple[str, str, int, bytes]]:
    """(topic, msgtype, log time ns, CDR bytes) of every message on `topics` (all when None), in log-time order."""
    with open_bag(path) as reader:
        if topics is None:
            conns = list(reader.connections)
        else:
            conns = [c for t in dict.fromkeys(topics) for c in _connections(reader, t, path)]
        for conn, ts, raw in _iter_raw(reader, conns, path):
            yield conn.topic, conn.msgtype, int(ts), bytes(raw)


def read_frames(path: str | Path, image_topic: str = IMAGE_TOPIC) -> Iterator[BagFrame]:
    """Decoded images of `image_topic` (sensor_msgs/Image or CompressedImage), in bag time order.

    With the default topic absent, the compressed one (/camera/image_raw/compressed) is used when present."""
    with open_bag(path) as reader:
        topics = {c.topic for c in reader.connections}
        if image_topic == IMAGE_TOPIC and image_topic not in topics and COMPRESSED_TOPIC in topics:
            image_topic = COMPRESSED_TOPIC
        conns = _connections(reader, image_topic, path)
        for conn in conns:
            if conn.msgtype not in (IMAGE_TYPE, COMPRESSED_TYPE):
                raise UserError(f"topic {image_topic} in {path} holds {conn.msgtype}, not images")
        for conn, _, raw in _iter_raw(reader, conns, path):
            msg = _deserialize(raw, conn.msgtype, path)
            if conn.msgtype == IMAGE_TYPE:
                image, encoding = decode_image(msg), str(msg.encoding)
            else:
                image, encoding = decode_compressed(msg), str(msg.format)
            stamp_ns = int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec)
            yield BagFrame(stamp_ns * 1e-9, image, str(msg.header.frame_id), encoding, stamp_ns)


def camera_info_to_dict(msg: Any) -> dict:
    """sensor_msgs/CameraInfo message (rosbags or rclpy) -> plain-data dict (contract field names)."""
    return {"width": int(msg.width), "height": int(msg.height), "distortion_model": str(msg.distortion_model),
            "d": [float(x) for x in msg.d], "k": [float(x) for x in msg.k], "r": [float(x) for x in msg.r],
            "p": [float(x) for x in msg.p], "frame_id": str(msg.header.frame_id)}


def read_camera_info(path: str | Path, topic: str = INFO_TOPIC) -> dict | None:
    """The first CameraInfo on `topic` as plain data, or None when the bag has no such topic."""
    with open_bag(path) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            return None
        if any(c.msgtype != INFO_TYPE for c in conns):
            raise UserError(f"topic {topic} in {path} holds {conns[0].msgtype}, not {INFO_TYPE}")
        for conn, _, raw in _iter_raw(reader, conns, path):
            return camera_info_to_dict(_deserialize(raw, conn.msgtype, path))
    return None


# ---------------------------------------------------------------------------------------------- writing

def _stamp_ns(stamp: float | int) -> int:
    """int -> nanoseconds as given; float -> seconds."""
    if isinstance(stamp, (int, np.integer)):
        return int(stamp)
    return int(round(float(stamp) * 1e9))


def _header(stamp_ns: int, frame_id: str) -> Any:
    t = typestore().types
    return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9,
                                                                            nanosec=stamp_ns % 10**9),
                                    frame_id=frame_id)


def encode_image(image: np.ndarray, encoding: str) -> tuple[int, np.ndarray]:
    """(H, W, 3) uint8 RGB, or (H, W) uint8/uint16 grey -> (step, flat uint8 data) in `encoding`."""
    img = np.asarray(image)
    if encoding in ("rgb8", "bgr8"):
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        if img.dtype != np.uint8 or img.shape[2] != 3:
            raise UserError(f"{encoding} needs (H, W, 3) uint8 images, got {img.shape} {img.dtype}")
        if encoding == "bgr8":
            img = img[..., ::-1]
    elif encoding == "mono8":
        if img.ndim == 3:
            img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
        if img.dtype != np.uint8:
            raise UserError(f"mono8 needs uint8 images, got {img.dtype}")
    elif encoding == "mono16":
        if img.ndim != 2 or img.dtype != np.uint16:
            raise UserError(f"mono16 needs (H, W) uint16 images, got {img.shape} {img.dtype}")
        img = img.astype("<u2").view(np.uint8)
    else:
        raise UserError(f"cannot write encoding {encoding!r} (rgb8, bgr8, mono8, mono16)")
    img = np.ascontiguousarray(img)
    return int(img.strides[0]), img.reshape(-1).view(np.uint8)


def _camera_info_msg(info: dict, stamp_ns: int) -> Any:
    t = typestore().types
    return t[INFO_TYPE](
        header=_header(stamp_ns, str(info.get("frame_id", ""))), height=int(info["height"]),
        width=int(info["width"]), distortion_model=str(info.get("distortion_model", "plumb_bob")),
        d=np.asarray(info.get("d", []), np.float64), k=np.asarray(info["k"], np.float64),
        r=np.asarray(info.get("r", np.eye(3).ravel()), np.float64), p=np.asarray(info["p"], np.float64),
        binning_x=0, binning_y=0,
        roi=t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def write_sequence_bag(path: str | Path, images: Iterable[tuple[float | int, np.ndarray]], nominal: dict,
                       truth: dict | None, storage: str = "mcap", encoding: str = "rgb8", frame_id: str = "camera",
                       overwrite: bool = False, compression: str | None = None) -> Path:
    """Write a camera sequence: per image a /camera/image_raw Image (or, with compression="jpeg"|"png", a
    /camera/image_raw/compressed CompressedImage), a /camera/camera_info (`nominal`) and, when `truth` is given, a
    /ground_truth/camera_info, all stamped with the image's stamp (float seconds, or int nanoseconds).

    The bag directory must not exist (unless overwrite); a failed write leaves nothing behind."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    if storage not in STORAGES:
        raise UserError(f"unknown storage {storage!r} (choose {' or '.join(STORAGES)})")
    if compression not in (None, "jpeg", "png"):
        raise UserError(f"unknown compression {compression!r} (jpeg or png)")
    out = Path(path)
    if out.exists():
        if not overwrite:
            raise UserError(f"{out} exists already (remove it or pass --overwrite)")
        if out.is_dir() and (out / "metadata.yaml").exists():
            shutil.rmtree(out)
        else:
            raise UserError(f"{out} exists and is not a bag; not overwriting")
    if not out.parent.exists():
        raise UserError(f"output folder {out.parent} does not exist")
    ts = typestore()
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    # CameraInfo shares its image's frame (ROS convention), whatever the dicts say.
    nominal = {**nominal, "frame_id": frame_id}
    truth = None if truth is None else {**truth, "frame_id": frame_id}
    ok = False
    try:
        with Writer(out, version=9, storage_plugin=plugin) as writer:
            img_type = IMAGE_TYPE if compression is None else COMPRESSED_TYPE
            c_img = writer.add_connection(IMAGE_TOPIC if compression is None else COMPRESSED_TOPIC, img_type,
                                          typestore=ts)
            c_info = writer.add_connection(INFO_TOPIC, INFO_TYPE, typestore=ts)
            c_truth = writer.add_connection(TRUTH_TOPIC, INFO_TYPE, typestore=ts) if truth is not None else None
            for stamp, image in images:
                ns = _stamp_ns(stamp)
                header = _header(ns, frame_id)
                if compression is None:
                    step, data = encode_image(image, encoding)
                    img = np.asarray(image)
                    msg = ts.types[IMAGE_TYPE](header=header, height=img.shape[0], width=img.shape[1],
                                               encoding=encoding, is_bigendian=0, step=step, data=data)
                else:
                    bgr = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR) if np.ndim(image) == 3 \
                        else np.asarray(image)
                    okc, buf = cv2.imencode(".jpg" if compression == "jpeg" else ".png", bgr)
                    if not okc:
                        raise UserError(f"cannot {compression}-encode an image of shape {np.shape(image)}")
                    msg = ts.types[COMPRESSED_TYPE](header=header, format=compression, data=buf.reshape(-1))
                writer.write(c_img, ns, ts.serialize_cdr(msg, img_type))
                writer.write(c_info, ns, ts.serialize_cdr(_camera_info_msg(nominal, ns), INFO_TYPE))
                if c_truth is not None:
                    writer.write(c_truth, ns, ts.serialize_cdr(_camera_info_msg(truth, ns), INFO_TYPE))
        ok = True
    except UserError:
        raise
    except OSError as e:
        raise UserError(f"cannot write bag {out}: {e}") from None
    finally:
        if not ok and out.exists():
            shutil.rmtree(out, ignore_errors=True)
    return out

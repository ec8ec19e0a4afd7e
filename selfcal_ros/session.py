"""The node's ROS-free session pieces: the frame queue between the image callback and the ingest thread, the
calibration file (resume, atomic save, leftovers of an interrupted save), and the fail points the reliability
tests inject. `node.py` wires them to ROS; a researcher can drive them without rclpy.
"""
from __future__ import annotations

import errno
import os
import threading
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from selfcal_ros.errors import UserError


def parse_failpoints(text: str) -> dict[str, int]:
    """"worker_round:2,ingest:*" -> {"worker_round": 2, "ingest": -1} (-1: always)."""
    out: dict[str, int] = {}
    for item in filter(None, (x.strip() for x in text.split(","))):
        name, _, n = item.partition(":")
        out[name] = -1 if n in ("*", "") else int(n) if n.isdigit() else 0
    return out


class FrameQueue:
    """Bounded FIFO of decoded frames between the image callback and the ingest thread; when full the *oldest*
    frame is dropped (the newest motion matters most) and counted. `wait_idle` lets the worker give way to the
    ingest: the solver holds the GIL inside each call into GTSAM, and an image thread that waits there each time
    it releases the GIL (cv2, torch) fell behind a 10 Hz stream (measured: ingest p90 185 ms, 17.8 ms with it)."""

    def __init__(self, size: int) -> None:
        self.items: deque = deque()
        self.size = size
        self.dropped = 0
        self.peak = 0                  # high-water mark: the bench and diagnostics show the bound holds
        self.busy = False              # an item was taken and is being ingested
        self.cond = threading.Condition()

    def __len__(self) -> int:
        return len(self.items)

    def put(self, item: Any) -> None:
        with self.cond:
            while len(self.items) >= self.size:
                self.items.popleft()
                self.dropped += 1
            self.items.append(item)
            self.peak = max(self.peak, len(self.items))
            self.cond.notify_all()

    def get(self, timeout: float) -> Any | None:
        with self.cond:
            if not self.items:
                self.cond.wait(timeout)
            self.busy = bool(self.items)
            return self.items.popleft() if self.items else None

    def done(self) -> None:
        """The item from get() is ingested."""
        with self.cond:
            self.busy = False
            self.cond.notify_all()

    def wait_idle(self, timeout: float) -> bool:
        """Block until no frame waits or is being ingested (at most `timeout` s) -> whether it is idle."""
        with self.cond:
            return self.cond.wait_for(lambda: not self.items and not self.busy, timeout)


def default_calibration_file(camera_name: str) -> Path:
    return Path(os.environ.get("HOME", ".")) / ".ros" / "selfcal_ros" / f"{camera_name}.yaml"


@dataclass(frozen=True)
class Resumed:
    """A persisted calibration: the camera, and its file's D and distortion model (the nominal lens)."""
    camera: Any
    lens_info: dict


@dataclass
class CalibrationStore:
    """The camera_info YAML a session persists its accepted calibrations in. Each method reports problems as
    text (for the caller to log) rather than raising: persistence trouble never stops the calibration."""
    path: Path
    camera_model: str = "pinhole"
    camera_name: str = "camera"
    refine_distortion: bool = False

    def clean_stale_temp(self) -> list[str]:
        """A process killed inside the atomic writer leaves its temp file (never the target): remove those ->
        one note per removed file."""
        notes = []
        for tmp in self.path.parent.glob(f".{self.path.name}.*.tmp"):
            try:
                tmp.unlink()
                notes.append(f"removed {tmp.name}, left by a save that was interrupted")
            except OSError:
                pass
        return notes

    def write_problem(self) -> str | None:
        """Why the file cannot be written (say it at start-up, not at the first accept), or None."""
        parent = self.path.parent
        try:
            if parent.exists() and not parent.is_dir():
                raise NotADirectoryError(errno.ENOTDIR, f"{parent} is not a directory")
            parent.mkdir(parents=True, exist_ok=True)
            problem = ("it is a directory" if self.path.is_dir() else
                       None if os.access(parent, os.W_OK) else f"{parent} is not writable")
        except OSError as e:
            problem = e.strerror or type(e).__name__
        return f"calibration file {self.path} cannot be written ({problem})" if problem else None

    def resume(self) -> Resumed | str | None:
        """The persisted calibration; a warning (str) when the file is unusable (a corrupt one is set aside as
        <file>.corrupt); None without a file."""
        from selfcal_ros.core.camera import PinholeCamera, read_camera_info_yaml
        from selfcal_ros.core.fisheye_camera import FisheyeCamera

        if not self.path.is_file():
            return None
        try:
            info = read_camera_info_yaml(self.path)
            # A fisheye file keeps its native parameters beside the equidistant K, D (FisheyeCamera.save_yaml).
            cam = PinholeCamera.from_camera_info(info) if self.camera_model == "pinhole" else \
                FisheyeCamera.load_yaml(self.path, self.camera_model)
        except UserError as e:
            bad = self.path.with_name(self.path.name + ".corrupt")
            try:
                os.replace(self.path, bad)
                kept = f"file kept as {bad}"
            except OSError as oe:
                kept = f"could not set it aside ({oe.strerror})"
            return f"calibration file unusable ({e}); starting from the nominal K, {kept}"
        if self.camera_model == "pinhole" and self.refine_distortion:   # the saved D is what was learned
            from selfcal_ros.core.distortion import NO_LENS, DistortedPinhole, LensDistortion

            try:
                cam = DistortedPinhole.of(cam, LensDistortion.from_camera_info(info) or NO_LENS)
            except UserError as e:
                return f"calibration file D unusable ({e}); starting from the nominal K"
        return Resumed(cam, {k: info[k] for k in ("d", "distortion_model")})

    def save(self, cam: Any, d: list[float], model: str) -> str | None:
        """Atomic write (temp file, fsync, rename): a crash or power cut leaves the old or the new file ->
        None, or why it failed. A fisheye camera writes its equidistant K, D plus the native block."""
        try:
            if hasattr(cam, "camera_info_and_residual"):
                cam.save_yaml(self.path, self.camera_name)
            else:
                cam.save_yaml(self.path, self.camera_name, d, model)
        except (OSError, UserError) as e:
            return f"cannot save calibration to {self.path}: {getattr(e, 'strerror', None) or e}"
        return None

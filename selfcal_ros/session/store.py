"""The calibration file of a session: resume, atomic save, leftovers of an interrupted save."""
from __future__ import annotations

import errno
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from selfcal_ros.errors import UserError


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
        from selfcal_ros.core.cameras.calib_file import read_camera_info_yaml
        from selfcal_ros.core.cameras.registry import camera_from_yaml

        if not self.path.is_file():
            return None
        try:
            info = read_camera_info_yaml(self.path)
            # A fisheye file keeps its native parameters beside the equidistant K, D (FisheyeCamera.save_yaml).
            cam = camera_from_yaml(self.path, self.camera_model)
        except UserError as e:
            bad = self.path.with_name(self.path.name + ".corrupt")
            try:
                os.replace(self.path, bad)
                kept = f"file kept as {bad}"
            except OSError as oe:
                kept = f"could not set it aside ({oe.strerror})"
            return f"calibration file unusable ({e}); starting from the nominal K, {kept}"
        if self.camera_model == "pinhole" and self.refine_distortion:   # the saved D is what was learned
            from selfcal_ros.core.cameras.distorted import NO_LENS, DistortedPinhole, LensDistortion

            try:
                cam = DistortedPinhole.of(cam, LensDistortion.from_camera_info(info) or NO_LENS)
            except UserError as e:
                return f"calibration file D unusable ({e}); starting from the nominal K"
        return Resumed(cam, {k: info[k] for k in ("d", "distortion_model")})

    def save(self, cam: Any, d: list[float], model: str) -> str | None:
        """Atomic write (temp file, fsync, rename): a crash or power cut leaves the old or the new file ->
        None, or why it failed. A fisheye camera writes its equidistant K, D plus the native block."""
        try:
            cam.save_yaml(self.path, self.camera_name, d, model)
        except (OSError, UserError) as e:
            return f"cannot save calibration to {self.path}: {getattr(e, 'strerror', None) or e}"
        return None

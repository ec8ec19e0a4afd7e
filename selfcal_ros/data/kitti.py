"""KITTI raw drives and odometry sequences (images, timestamps, rectified calibration), and the eigen / eigen_zhou
split files.

Raw layout: <date>/calib_cam_to_cam.txt and <date>/<date>_drive_XXXX_sync/image_0N/{data/*.png, timestamps.txt}.
K of camera N is the left 3x3 of P_rect_0N at size S_rect_0N (the images are rectified); a calib file may hold only
those fields.
Odometry layout: sequences/NN/{calib.txt, times.txt, image_N/*.png}; K of camera N is the left 3x3 of PN, at the
images' own size; times.txt holds seconds from the sequence's start.
Cameras 0, 1 are grey, 2, 3 colour, in both.
"""
from __future__ import annotations

import calendar
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.errors import UserError

SPLITS_DIR = Path(__file__).resolve().parents[1] / "assets" / "splits"
FRAME_PERIOD_NS = 100_000_000                    # 10 Hz, when a drive has no timestamps.txt
FALLBACK_EPOCH_NS = 1_317_000_000 * 10**9        # 2011-09-26 UTC: used when the drive's date cannot be parsed
FRAME_IDS = {0: "camera_gray_left", 1: "camera_gray_right", 2: "camera_color_left", 3: "camera_color_right"}
_IMAGE_EXT = (".png", ".jpg", ".jpeg")


@dataclass
class KittiDrive:
    """One camera of one drive. image_paths: sorted frame files; stamps_ns: (N,) int64; K: (3, 3) at the images'
    actual size (width, height); colour: True for cameras 2, 3."""
    path: Path
    camera: int
    image_paths: list[Path]
    stamps_ns: np.ndarray
    K: np.ndarray
    width: int
    height: int
    calib_path: Path
    d: list[float] | None = None     # plumb_bob D_0N of the raw (unrectified) frames; None for rectified ones

    @property
    def colour(self) -> bool:
        return self.camera in (2, 3)

    @property
    def frame_id(self) -> str:
        return FRAME_IDS[self.camera]

    def __len__(self) -> int:
        return len(self.image_paths)

    def images(self) -> Iterator[np.ndarray]:
        """(H, W, 3) uint8 RGB for colour cameras, (H, W) uint8 for grey ones, in frame order."""
        for p in self.image_paths:
            yield load_image(p, self.colour)


def load_image(path: Path, colour: bool = True) -> np.ndarray:
    """A KITTI frame: (H, W, 3) uint8 RGB when `colour`, else (H, W) uint8 (16-bit files keep their top 8 bits)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise UserError(f"cannot read image {path}")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if colour:
        if img.ndim == 2:
            return np.repeat(img[..., None], 3, axis=2)
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    if img.ndim == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    return img


def read_calib(path: str | Path) -> dict[str, np.ndarray]:
    """A KITTI calib file (`key: v1 v2 ...` lines) -> {key: float64 array}. Non-numeric values (calib_time) skipped."""
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"cannot read calibration {p}: {e}") from None
    out: dict[str, np.ndarray] = {}
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            continue
        try:
            out[key.strip()] = np.array([float(x) for x in value.split()], np.float64)
        except ValueError:
            continue
    return out


def camera_intrinsics(calib: dict[str, np.ndarray], camera: int,
                      source: str = "calib") -> tuple[np.ndarray, tuple[int, int] | None]:
    """(K (3, 3), (width, height) from S_rect_0N or None) of `camera` in a parsed calib file."""
    return projection_K(calib, f"P_rect_0{camera}", camera, source), _size(calib, f"S_rect_0{camera}")


def camera_at_image_size(K: np.ndarray, size: tuple[int, int] | None, width: int, height: int) -> PinholeCamera:
    """The camera of images (width, height) whose calibration K is for `size` (S_rect_0N; None: the same size):
    images resized after rectification carry K rescaled with them (Camera.scaled, the pixel-centre rule)."""
    if size is None or size == (width, height):
        return PinholeCamera.from_K(K, width, height)
    return PinholeCamera.from_K(K, *size).scaled(width, height)


def projection_K(calib: dict[str, np.ndarray], key: str, camera: int, source: str) -> np.ndarray:
    """K (3, 3): the left 3x3 of the 3x4 projection `key` of a parsed calib file, checked."""
    P = calib.get(key)
    if P is None or P.size != 12:
        raise UserError(f"{source}: no valid {key} (12 numbers) for camera {camera}")
    K = P.reshape(3, 4)[:, :3].copy()
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise UserError(f"{source}: {key} has invalid focal lengths")
    return K


def _size(calib: dict[str, np.ndarray], key: str) -> tuple[int, int] | None:
    """(width, height) from a calib file's S_* entry, None when it has none."""
    size = calib.get(key)
    return (int(round(size[0])), int(round(size[1]))) if size is not None and size.size == 2 else None


def raw_intrinsics(calib: dict[str, np.ndarray], camera: int, source: str = "calib"
                   ) -> tuple[np.ndarray, list[float], tuple[int, int] | None]:
    """(K (3, 3), plumb_bob D (5), (width, height) from S_0N or None) of the raw, distorted `camera`: K_0N, D_0N."""
    K, D = calib.get(f"K_0{camera}"), calib.get(f"D_0{camera}")
    if K is None or K.size != 9 or D is None or D.size != 5:
        raise UserError(f"{source}: raw frames need K_0{camera} (9 numbers) and D_0{camera} (5, plumb_bob)")
    K = K.reshape(3, 3).copy()
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.all(np.isfinite(D)):
        raise UserError(f"{source}: K_0{camera} / D_0{camera} are invalid")
    return K, [float(x) for x in D], _size(calib, f"S_0{camera}")


def find_calib(drive_dir: Path) -> Path:
    """calib_cam_to_cam.txt in the drive folder's parent (the date folder, KITTI's layout) or the drive itself."""
    for p in (drive_dir.parent / "calib_cam_to_cam.txt", drive_dir / "calib_cam_to_cam.txt"):
        if p.is_file():
            return p
    raise UserError(f"no calib_cam_to_cam.txt next to {drive_dir} (looked in {drive_dir.parent} and the drive)")


def _parse_stamp(line: str) -> int:
    """'2011-09-26 13:02:25.964389445' -> ns since the epoch (UTC), exact to the nanosecond."""
    m = re.fullmatch(r"(\d{4})-(\d{2})-(\d{2})[ T](\d{2}):(\d{2}):(\d{2})(?:\.(\d{1,9}))?", line.strip())
    if not m:
        raise ValueError(line)
    y, mo, d, h, mi, s = (int(x) for x in m.groups()[:6])
    frac = (m.group(7) or "").ljust(9, "0")
    return calendar.timegm((y, mo, d, h, mi, s)) * 10**9 + int(frac)


def _read_times(path: str | Path, parse, what: str) -> np.ndarray:
    """One time per line -> (N,) int64 ns; blank lines skipped, a line `parse` refuses (ValueError) is a
    UserError naming the file, the line and `what` it should be."""
    out = []
    for i, line in enumerate(Path(path).read_text().splitlines()):
        if not line.strip():
            continue
        try:
            out.append(parse(line))
        except ValueError:
            raise UserError(f"{path}:{i + 1}: not {what}: {line.strip()[:40]!r}") from None
    return np.asarray(out, np.int64)


def read_timestamps(path: str | Path) -> np.ndarray:
    """KITTI timestamps.txt -> (N,) int64 ns. Blank lines are skipped; a malformed line is a UserError."""
    return _read_times(path, _parse_stamp, "a KITTI timestamp")


def write_timestamps(path: str | Path, stamps_ns: np.ndarray) -> None:
    """(N,) int64 ns -> KITTI timestamps.txt ('YYYY-MM-DD HH:MM:SS.nnnnnnnnn' per line, UTC)."""
    import time

    lines = []
    for ns in np.asarray(stamps_ns, np.int64):
        sec, frac = divmod(int(ns), 10**9)
        lines.append(time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(sec)) + f".{frac:09d}")
    Path(path).write_text("\n".join(lines) + "\n")


def write_calib(path: str | Path, K: np.ndarray, size: tuple[int, int], camera: int = 2) -> None:
    """A minimal calib_cam_to_cam.txt for rectified images: S_rect/R_rect/P_rect of `camera` (+ R_rect_00)."""
    P = np.zeros((3, 4))
    P[:, :3] = K
    fmt = lambda a: " ".join(f"{x:.12e}" for x in np.ravel(a))  # noqa: E731
    n = f"0{camera}"
    text = ["calib_time: synthetic", f"S_0{camera}: {fmt(size)}", f"K_0{camera}: {fmt(K)}",
            f"D_0{camera}: {fmt(np.zeros(5))}", f"R_0{camera}: {fmt(np.eye(3))}", f"T_0{camera}: {fmt(np.zeros(3))}",
            f"S_rect_{n}: {fmt(size)}", f"R_rect_{n}: {fmt(np.eye(3))}", f"P_rect_{n}: {fmt(P)}"]
    if camera != 0:
        text.insert(1, f"R_rect_00: {fmt(np.eye(3))}")
    Path(path).write_text("\n".join(text) + "\n")


def _date_epoch_ns(drive_dir: Path) -> int:
    m = re.match(r"(\d{4})_(\d{2})_(\d{2})", drive_dir.name) or re.match(r"(\d{4})_(\d{2})_(\d{2})",
                                                                        drive_dir.parent.name)
    if m:
        try:
            return calendar.timegm((int(m[1]), int(m[2]), int(m[3]), 0, 0, 0)) * 10**9
        except (ValueError, OverflowError):
            pass
    return FALLBACK_EPOCH_NS


def _times_for(path: Path, read, n: int, what: str) -> np.ndarray | None:
    """The first n times (int64 ns) of a times file read by `read`, None when there is no such file; a file
    with fewer than n is a UserError."""
    if not path.is_file():
        return None
    t = read(path)
    if len(t) < n:
        raise UserError(f"{path}: {len(t)} {what} for {n} images")
    return t[:n]


def is_odometry_sequence(folder: Path) -> bool:
    """True for a KITTI odometry sequence folder (calib.txt beside image_N/), as opposed to a raw drive."""
    return (folder / "calib.txt").is_file() and any(p.is_dir() for p in folder.glob("image_?"))


def _seconds_ns(line: str) -> int:
    t = float(line)
    if not np.isfinite(t):
        raise ValueError(line)
    return round(t * 1e9)


def read_odometry_times(path: str | Path) -> np.ndarray:
    """An odometry times.txt (seconds from the start, one per line) -> (N,) int64 ns from the start."""
    return _read_times(path, _seconds_ns, "a finite time in seconds")


def load_odometry_sequence(seq_dir: str | Path, camera: int = 0) -> KittiDrive:
    """Index one camera of a KITTI odometry sequence (sequences/NN): image_N/*.png, calib.txt's PN, times.txt.
    The stamps start at FALLBACK_EPOCH_NS (a sequence has no date); 10 Hz when times.txt is missing."""
    seq = Path(seq_dir)
    img_dir = seq / f"image_{camera}"
    paths = sorted(p for p in img_dir.iterdir() if p.suffix.lower() in _IMAGE_EXT) if img_dir.is_dir() else []
    if not paths:
        have = sorted(p.name for p in seq.glob("image_?") if p.is_dir())
        raise UserError(f"no images in {img_dir}" + (f" (cameras present: {', '.join(have)})" if have else ""))
    calib_path = seq / "calib.txt"
    K = projection_K(read_calib(calib_path), f"P{camera}", camera, str(calib_path))
    h, w = load_image(paths[0], camera in (2, 3)).shape[:2]
    times = seq / "times.txt"
    rel = _times_for(times, read_odometry_times, len(paths), "times")
    if rel is None:
        rel = np.arange(len(paths), dtype=np.int64) * FRAME_PERIOD_NS
    elif np.any(np.diff(rel) <= 0):
        raise UserError(f"{times}: the times do not increase")
    return KittiDrive(seq, camera, paths, FALLBACK_EPOCH_NS + rel, K, w, h, calib_path)


def load_drive(drive_dir: str | Path, camera: int = 2, raw: bool = False) -> KittiDrive:
    """Index one camera of a KITTI raw drive, or of an odometry sequence (no images are decoded except the first,
    for its size).

    raw: the unrectified, distorted frames (raw_distorted_0N/ when the drive has it, else image_0N/ as in KITTI's
    unsynced extract) with K_0N and D_0N, instead of the rectified ones with P_rect_0N."""
    if camera not in FRAME_IDS:
        raise UserError(f"KITTI camera must be 0, 1, 2 or 3, got {camera}")
    drive = Path(drive_dir)
    if not drive.is_dir():
        raise UserError(f"KITTI drive folder not found: {drive}")
    if is_odometry_sequence(drive):
        if raw:
            raise UserError(f"{drive} is a KITTI odometry sequence: it has only rectified frames (drop --raw)")
        return load_odometry_sequence(drive, camera)
    cam_dir = drive / f"image_0{camera}"
    if raw and (drive / f"raw_distorted_0{camera}").is_dir():
        cam_dir = drive / f"raw_distorted_0{camera}"
    data_dir = cam_dir / "data"
    paths = sorted(p for p in data_dir.iterdir() if p.suffix.lower() in _IMAGE_EXT) if data_dir.is_dir() else []
    if not paths:
        have = sorted(p.name for p in drive.glob("image_0?") if (p / "data").is_dir())
        raise UserError(f"no images in {data_dir}" + (f" (cameras present: {', '.join(have)})" if have else ""))
    calib_path = find_calib(drive)
    d = None
    if raw:
        K, d, size = raw_intrinsics(read_calib(calib_path), camera, str(calib_path))
    else:
        K, size = camera_intrinsics(read_calib(calib_path), camera, str(calib_path))
    first = load_image(paths[0], camera in (2, 3))
    h, w = first.shape[:2]
    K = camera_at_image_size(K, size, w, h).K
    stamps = _times_for(cam_dir / "timestamps.txt", read_timestamps, len(paths), "timestamps")
    if stamps is None:
        stamps = _date_epoch_ns(drive) + np.arange(len(paths), dtype=np.int64) * FRAME_PERIOD_NS
    return KittiDrive(drive, camera, paths, stamps, K, w, h, calib_path, d)


# ---------------------------------------------------------------------------------------------- splits

@dataclass(frozen=True)
class SplitEntry:
    """One split line `<date>/<drive> <frame> <l|r>`; camera 2 for l, 3 for r."""
    folder: str
    frame: int
    side: str

    @property
    def camera(self) -> int:
        return 2 if self.side == "l" else 3

    def image_path(self, root: str | Path, ext: str = ".png") -> Path:
        """Where the frame lives under a KITTI raw root."""
        return Path(root) / self.folder / f"image_0{self.camera}" / "data" / f"{self.frame:010d}{ext}"


def read_split_file(path: str | Path) -> list[SplitEntry]:
    """Parse an eigen / eigen_zhou style split file."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"split file not found: {p}")
    out = []
    for i, line in enumerate(p.read_text().splitlines()):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 3 or parts[2] not in ("l", "r") or not parts[1].isdigit():
            raise UserError(f"{p}:{i + 1}: expected '<date>/<drive> <frame> <l|r>', got {line.strip()[:60]!r}")
        out.append(SplitEntry(parts[0], int(parts[1]), parts[2]))
    return out


def load_split(name: str | Path, part: str | None = None) -> list[SplitEntry]:
    """A split by file path, or a shipped one by name: load_split("eigen_zhou", "train"), ("eigen", "test")."""
    p = Path(name)
    if p.is_file():
        return read_split_file(p)
    if part is None:
        raise UserError(f"split {name!r} is not a file; give a part too, e.g. load_split('eigen_zhou', 'train')")
    shipped = SPLITS_DIR / str(name) / f"{part}_files.txt"
    if not shipped.is_file():
        have = sorted(f"{d.name}/{f.stem[:-6]}" for d in SPLITS_DIR.glob("*") for f in d.glob("*_files.txt"))
        raise UserError(f"no split {name}/{part} (shipped: {', '.join(have) or 'none'})")
    return read_split_file(shipped)

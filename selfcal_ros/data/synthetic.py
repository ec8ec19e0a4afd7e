"""Synthetic driving sequences with exact ground truth: K, per-pixel depth and camera poses.

`generate()` renders a textured street (data/scene.py) along a trajectory (data/motion.py). Same arguments, same
bytes. `write_bag` / `write_kitti` store a sequence as a ROS 2 bag (DESIGN.md §3 topics) or in the KITTI raw layout.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Iterator

import numpy as np

from selfcal_ros.data.camerainfo import KITTI_K, KITTI_SIZE, camera_info_dict, make_K, perturb_K, scale_K
from selfcal_ros.data.motion import MOTIONS, make_trajectory
from selfcal_ros.data.texture import TextureAtlas
from selfcal_ros.data.scene import BACKDROP_M, StreetLayout, StreetRenderer, build_layout, make_atlas
from selfcal_ros.data.scene import pixel_rays as _pixel_rays  # noqa: F401  (the camera-model hook: rays per pixel)

FRAME_RATE_HZ = 10.0
EPOCH_NS = 1_600_000_000 * 10**9     # first synthetic stamp (2020-09-13 UTC): a plausible, fixed wall-clock time
FRAME_ID = "camera"


@dataclass
class SyntheticSequence:
    """A rendered sequence.

    images (N, H, W, 3) uint8 RGB; depth (N, H, W) float32 z-depth metres, finite and > 0; poses (N, 4, 4) float64
    T_world_cam; K, K_nominal (3, 3) float64; stamps (N,) float64 seconds at 10 Hz; labels[i]: motion of the step
    (i-1 -> i); stamps_ns (N,) int64, the exact stamps written to bags."""
    images: np.ndarray
    depth: np.ndarray
    poses: np.ndarray
    K: np.ndarray
    K_nominal: np.ndarray
    stamps: np.ndarray
    motion: str
    labels: list[str] = field(default_factory=list)
    stamps_ns: np.ndarray | None = None

    @property
    def width(self) -> int:
        return int(self.images.shape[2])

    @property
    def height(self) -> int:
        return int(self.images.shape[1])

    def relative_pose(self, src: int, dst: int) -> np.ndarray:
        """T_dst_src (4, 4): maps points in camera `src` to camera `dst`."""
        return np.linalg.inv(self.poses[dst]) @ self.poses[src]

    def camera_info(self, nominal: bool = True, frame_id: str = FRAME_ID) -> dict:
        """CameraInfo plain data of the nominal (what /camera/camera_info claims) or the true K."""
        return camera_info_dict(self.K_nominal if nominal else self.K, self.width, self.height, frame_id)


def default_K(width: int, height: int) -> np.ndarray:
    """KITTI P_rect_02 scaled from 1242x375 to (width, height)."""
    return scale_K(KITTI_K, KITTI_SIZE, (width, height))


def _check(motion: str, frames: int, width: int, height: int, pitch_roll: float, nominal_error: float) -> None:
    if motion not in MOTIONS:
        raise ValueError(f"unknown motion {motion!r}; expected one of {', '.join(MOTIONS)}")
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    if width < 8 or height < 8:
        raise ValueError(f"image size must be at least 8x8, got {width}x{height}")
    if not 0 <= pitch_roll <= 2:
        raise ValueError(f"pitch_roll must be in [0, 2] deg/frame, got {pitch_roll}")
    if not 0 <= nominal_error < 1:
        raise ValueError(f"nominal_error must be in [0, 1), got {nominal_error}")


@lru_cache(maxsize=2)
def _atlas(seed: int) -> TextureAtlas:
    # Textures cost ~0.5 s and 30 MB; cached so repeated generate() calls with one seed are cheap (read-only).
    return make_atlas(seed)


@lru_cache(maxsize=4)
def _layout(seed: int, z_lo: float, z_hi: float) -> StreetLayout:
    return build_layout(seed, z_lo, z_hi, _atlas(seed))


class SyntheticRenderer:
    """Trajectory + scene for one seed: `frames()` yields (stamp_ns, image, depth) one frame at a time, so long
    sequences can be written without holding them in memory."""

    def __init__(self, motion: str = "turns", frames: int = 40, seed: int = 0, width: int = 640, height: int = 192,
                 fx: float | None = None, fy: float | None = None, cx: float | None = None, cy: float | None = None,
                 pitch_roll: float = 0.3, nominal_error: float = 0.0):
        _check(motion, frames, width, height, pitch_roll, nominal_error)
        K0 = default_K(width, height)
        self.K = make_K(fx if fx is not None else K0[0, 0], fy if fy is not None else K0[1, 1],
                        cx if cx is not None else K0[0, 2], cy if cy is not None else K0[1, 2])
        if min(self.K[0, 0], self.K[1, 1]) <= 0:
            raise ValueError("focal lengths must be > 0")
        self.K_nominal = perturb_K(self.K, nominal_error, seed)
        self.motion, self.width, self.height = motion, width, height
        self.poses, self.labels = make_trajectory(motion, frames, np.random.default_rng([seed, 2]), pitch_roll)
        z = self.poses[:, 2, 3]
        # Scene extent in whole 50 m blocks, so nearby trajectories share one cached layout.
        z_lo = float(np.floor((z.min() - 40) / 50) * 50)
        z_hi = float(np.ceil((z.max() + BACKDROP_M + 20) / 50) * 50)
        self.renderer = StreetRenderer(_layout(int(seed), z_lo, z_hi), self.K, width, height)
        self.stamps_ns = EPOCH_NS + np.arange(frames, dtype=np.int64) * int(1e9 / FRAME_RATE_HZ)

    def __len__(self) -> int:
        return len(self.poses)

    def render(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame i: (image (H, W, 3) uint8, depth (H, W) float32)."""
        return self.renderer.render(self.poses[i], i / FRAME_RATE_HZ)

    def frames(self) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        for i in range(len(self)):
            yield (int(self.stamps_ns[i]), *self.render(i))


def generate(motion: str = "turns", frames: int = 40, seed: int = 0, width: int = 640, height: int = 192,
             fx: float | None = None, fy: float | None = None, cx: float | None = None, cy: float | None = None,
             pitch_roll: float = 0.3, nominal_error: float = 0.0) -> SyntheticSequence:
    """Render a whole sequence into memory (N x H x W x 3 bytes + 4 N H W bytes of depth)."""
    r = SyntheticRenderer(motion, frames, seed, width, height, fx, fy, cx, cy, pitch_roll, nominal_error)
    images = np.empty((frames, height, width, 3), np.uint8)
    depth = np.empty((frames, height, width), np.float32)
    for i in range(frames):
        images[i], depth[i] = r.render(i)
    return SyntheticSequence(images, depth, r.poses, r.K, r.K_nominal, r.stamps_ns / 1e9,
                             motion, list(r.labels), r.stamps_ns.copy())


def write_bag(seq: SyntheticSequence, path: str | Path, storage: str = "mcap", overwrite: bool = False) -> Path:
    """Write /camera/image_raw (rgb8), /camera/camera_info (nominal) and /ground_truth/camera_info (truth)."""
    from selfcal_ros.data.bags import write_sequence_bag

    stamps = seq.stamps_ns if seq.stamps_ns is not None else np.round(seq.stamps * 1e9).astype(np.int64)
    return write_sequence_bag(path, ((int(s), img) for s, img in zip(stamps, seq.images)),
                              seq.camera_info(nominal=True), seq.camera_info(nominal=False),
                              storage=storage, encoding="rgb8", frame_id=FRAME_ID, overwrite=overwrite)


def write_kitti(seq: SyntheticSequence, out_dir: str | Path, date: str = "2020_09_13", drive: int = 0) -> Path:
    """Write the sequence in the KITTI raw layout; returns the drive folder.

    <out>/<date>/calib_cam_to_cam.txt (truth as P_rect_02 / S_rect_02), and calib_cam_to_cam_nominal.txt when the
    nominal differs; <drive>/image_02/data/%010d.png + timestamps.txt; GT depth as
    <drive>/proj_depth/groundtruth/image_02/%010d.png (uint16, metres x 256, KITTI's depth format) and
    <drive>/depth_02/data/%010d.npy (float32 metres); <drive>/poses.txt (T_world_cam, 12 values per line, row-major
    3x4, KITTI odometry format)."""
    from selfcal_ros.data.kitti import write_calib, write_timestamps
    import cv2

    out = Path(out_dir)
    date_dir = out / date
    drive_dir = date_dir / f"{date}_drive_{drive:04d}_sync"
    img_dir = drive_dir / "image_02" / "data"
    png_depth = drive_dir / "proj_depth" / "groundtruth" / "image_02"
    npy_depth = drive_dir / "depth_02" / "data"
    for p in (img_dir, png_depth, npy_depth):
        p.mkdir(parents=True, exist_ok=True)
    write_calib(date_dir / "calib_cam_to_cam.txt", seq.K, (seq.width, seq.height), camera=2)
    if not np.allclose(seq.K_nominal, seq.K):
        write_calib(date_dir / "calib_cam_to_cam_nominal.txt", seq.K_nominal, (seq.width, seq.height), camera=2)
    stamps = seq.stamps_ns if seq.stamps_ns is not None else np.round(seq.stamps * 1e9).astype(np.int64)
    write_timestamps(drive_dir / "image_02" / "timestamps.txt", stamps)
    for i, (img, dep) in enumerate(zip(seq.images, seq.depth)):
        cv2.imwrite(str(img_dir / f"{i:010d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(png_depth / f"{i:010d}.png"), np.clip(np.round(dep * 256.0), 1, 65535).astype(np.uint16))
        np.save(npy_depth / f"{i:010d}.npy", dep)
    np.savetxt(drive_dir / "poses.txt", seq.poses[:, :3, :].reshape(len(seq.poses), 12), fmt="%.9e")
    return drive_dir

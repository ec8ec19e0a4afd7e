"""Synthetic driving sequences with exact ground truth: K, per-pixel depth and camera poses.

`generate()` renders a textured street (data/scene.py) along a trajectory (data/motion.py). Same arguments, same
bytes. `write_bag` / `write_kitti` store a sequence as a ROS 2 bag (DESIGN.md §3 topics) or in the KITTI raw layout.

Camera models: pinhole (default), or a fisheye `ucm` | `eucm` | `ds` (core/fisheye.py) rendered through the model's
own unprojection. For a fisheye: depth is the RANGE (metres along the unit ray, what FisheyeModel.unproject pairs
with; the sky / backdrop, textured as if at infinity, reads scene.SKY_RANGE_M = 1000 m), `valid` marks the lens'
image circle (pixels outside it are black with depth 0), K / K_nominal hold the
native (fx, fy, cx, cy) and `camera` / `camera_nominal` the full native cameras; bags carry their `equidistant` fit.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from selfcal_ros.data.camerainfo import KITTI_K, KITTI_SIZE, camera_info_dict, make_K, perturb_K, scale_K
from selfcal_ros.data.motion import MOTIONS, make_trajectory
from selfcal_ros.data.texture import TextureAtlas
from selfcal_ros.data.scene import BACKDROP_M, StreetLayout, StreetRenderer, build_layout, make_atlas
from selfcal_ros.data.scene import pixel_rays as _pixel_rays  # noqa: F401  (the camera-model hook: rays per pixel)

CAMERA_MODELS = ("pinhole", "ucm", "eucm", "ds")

FRAME_RATE_HZ = 10.0
EPOCH_NS = 1_600_000_000 * 10**9     # first synthetic stamp (2020-09-13 UTC): a plausible, fixed wall-clock time
FRAME_ID = "camera"


@dataclass
class SyntheticSequence:
    """A rendered sequence.

    images (N, H, W, 3) uint8 RGB; depth (N, H, W) float32 z-depth metres, finite and > 0; poses (N, 4, 4) float64
    T_world_cam; K, K_nominal (3, 3) float64; stamps (N,) float64 seconds at 10 Hz; labels[i]: motion of the step
    (i-1 -> i); stamps_ns (N,) int64, the exact stamps written to bags.

    Fisheye (camera_model ucm | eucm | ds): depth is the range in metres (0 outside `valid`); valid (H, W) bool is
    the lens' image circle (None for pinhole: every pixel); camera / camera_nominal: FisheyeCamera truth / nominal."""
    images: np.ndarray
    depth: np.ndarray
    poses: np.ndarray
    K: np.ndarray
    K_nominal: np.ndarray
    stamps: np.ndarray
    motion: str
    labels: list[str] = field(default_factory=list)
    stamps_ns: np.ndarray | None = None
    camera_model: str = "pinhole"
    valid: np.ndarray | None = None
    camera: Any = None               # FisheyeCamera (truth) for fisheye models
    camera_nominal: Any = None       # FisheyeCamera (what camera_info claims) for fisheye models

    @property
    def width(self) -> int:
        return int(self.images.shape[2])

    @property
    def height(self) -> int:
        return int(self.images.shape[1])

    def relative_pose(self, src: int, dst: int) -> np.ndarray:
        """T_dst_src (4, 4): maps points in camera `src` to camera `dst`."""
        return np.linalg.inv(self.poses[dst]) @ self.poses[src]

    @property
    def depth_kind(self) -> str:
        """"z" (pinhole z-depth) or "range" (fisheye: distance along the unit ray)."""
        return "z" if self.camera_model == "pinhole" else "range"

    def camera_info(self, nominal: bool = True, frame_id: str = FRAME_ID) -> dict:
        """CameraInfo plain data of the nominal (what /camera/camera_info claims) or the true camera; a fisheye's is
        `equidistant` with K, D fitted to the native model over its field of view."""
        if self.camera_model != "pinhole":
            return _equidistant_info(self.camera_nominal if nominal else self.camera, frame_id)
        return camera_info_dict(self.K_nominal if nominal else self.K, self.width, self.height, frame_id)


def default_K(width: int, height: int) -> np.ndarray:
    """KITTI P_rect_02 scaled from 1242x375 to (width, height)."""
    return scale_K(KITTI_K, KITTI_SIZE, (width, height))


def _equidistant_info(camera: Any, frame_id: str) -> dict:
    """Equidistant CameraInfo of a FisheyeCamera (a fresh copy: callers may edit it)."""
    info = _equidistant_info_cached(camera, frame_id)
    return {k: list(v) if isinstance(v, list) else v for k, v in info.items()}


@lru_cache(maxsize=8)
def _equidistant_info_cached(camera: Any, frame_id: str) -> dict:
    # The Kannala-Brandt fit costs ~1 s at 640x480; a sequence asks for it once per bag topic.
    return camera.to_camera_info(frame_id)


def fisheye_cameras(camera_model: str, width: int, height: int, fx: float | None, fy: float | None,
                    cx: float | None, cy: float | None, alpha: float | None, beta: float | None, xi: float | None,
                    fov_deg: float, nominal_error: float, seed: int) -> tuple[Any, Any]:
    """(truth, nominal) FisheyeCamera: defaults from FisheyeCamera.default (fov_deg across the width), overrides by
    name; the nominal has fx, fy, cx, cy off by nominal_error exactly like the pinhole's (shape parameters exact)."""
    from selfcal_ros.core.fisheye_camera import FisheyeCamera

    given = {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "alpha": alpha, "beta": beta, "xi": xi}
    cam = FisheyeCamera.default(camera_model, width, height, fov_deg,
                                **{k: v for k, v in given.items() if v is not None})
    Kn = perturb_K(cam.K, nominal_error, seed)
    nominal = FisheyeCamera(camera_model, width, height, (Kn[0, 0], Kn[1, 1], Kn[0, 2], Kn[1, 2], *cam.params[4:]),
                            fov_deg)
    return cam, nominal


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
                 pitch_roll: float = 0.3, nominal_error: float = 0.0, camera_model: str = "pinhole",
                 alpha: float | None = None, beta: float | None = None, xi: float | None = None,
                 fov_deg: float = 190.0):
        _check(motion, frames, width, height, pitch_roll, nominal_error)
        if camera_model not in CAMERA_MODELS:
            raise ValueError(f"unknown camera model {camera_model!r}; expected one of {', '.join(CAMERA_MODELS)}")
        self.camera_model = camera_model
        self.camera = self.camera_nominal = None
        self.valid: np.ndarray | None = None
        if camera_model == "pinhole":
            K0 = default_K(width, height)
            self.K = make_K(fx if fx is not None else K0[0, 0], fy if fy is not None else K0[1, 1],
                            cx if cx is not None else K0[0, 2], cy if cy is not None else K0[1, 2])
            if min(self.K[0, 0], self.K[1, 1]) <= 0:
                raise ValueError("focal lengths must be > 0")
            self.K_nominal = perturb_K(self.K, nominal_error, seed)
        else:
            if not 0 < fov_deg <= 270:
                raise ValueError(f"fisheye field of view must be in (0, 270] degrees, got {fov_deg}")
            try:
                self.camera, self.camera_nominal = fisheye_cameras(camera_model, width, height, fx, fy, cx, cy,
                                                                   alpha, beta, xi, fov_deg, nominal_error, seed)
            except Exception as e:  # noqa: BLE001 - UserError from the camera's own validation
                raise ValueError(str(e)) from None
            self.K, self.K_nominal = self.camera.K, self.camera_nominal.K
        self.motion, self.width, self.height = motion, width, height
        self.poses, self.labels = make_trajectory(motion, frames, np.random.default_rng([seed, 2]), pitch_roll)
        z = self.poses[:, 2, 3]
        # Scene extent in whole 50 m blocks, so nearby trajectories share one cached layout.
        z_lo = float(np.floor((z.min() - 40) / 50) * 50)
        z_hi = float(np.ceil((z.max() + BACKDROP_M + 20) / 50) * 50)
        if camera_model == "pinhole":
            self.renderer = StreetRenderer(_layout(int(seed), z_lo, z_hi), self.K, width, height)
        else:
            rays, self.valid = self.camera.rays()
            # Outside the image circle any finite unit ray will do: those pixels are blacked out after rendering.
            bad = ~np.isfinite(rays).all(axis=0) | (np.linalg.norm(rays, axis=0) < 0.5)
            rays[:, bad] = np.array([0.0, 0.0, 1.0])[:, None]
            self.renderer = StreetRenderer(_layout(int(seed), z_lo, z_hi), self.K, width, height, rays=rays,
                                           wide=True)
        self.stamps_ns = EPOCH_NS + np.arange(frames, dtype=np.int64) * int(1e9 / FRAME_RATE_HZ)

    def __len__(self) -> int:
        return len(self.poses)

    def render(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame i: (image (H, W, 3) uint8, depth (H, W) float32; fisheye: range, black / 0 outside `valid`)."""
        image, depth = self.renderer.render(self.poses[i], i / FRAME_RATE_HZ)
        if self.valid is not None:
            image[~self.valid] = 0
            depth[~self.valid] = 0.0
        return image, depth

    def camera_info(self, nominal: bool = True, frame_id: str = FRAME_ID) -> dict:
        """CameraInfo plain data of the nominal or true camera (fisheye: its equidistant fit)."""
        if self.camera_model != "pinhole":
            return _equidistant_info(self.camera_nominal if nominal else self.camera, frame_id)
        return camera_info_dict(self.K_nominal if nominal else self.K, self.width, self.height, frame_id)

    def frames(self) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        for i in range(len(self)):
            yield (int(self.stamps_ns[i]), *self.render(i))


def generate(motion: str = "turns", frames: int = 40, seed: int = 0, width: int = 640, height: int = 192,
             fx: float | None = None, fy: float | None = None, cx: float | None = None, cy: float | None = None,
             pitch_roll: float = 0.3, nominal_error: float = 0.0, camera_model: str = "pinhole",
             alpha: float | None = None, beta: float | None = None, xi: float | None = None,
             fov_deg: float = 190.0) -> SyntheticSequence:
    """Render a whole sequence into memory (N x H x W x 3 bytes + 4 N H W bytes of depth).

    camera_model pinhole | ucm | eucm | ds; alpha, beta, xi, fov_deg: fisheye shape and lens field of view
    (defaults: FisheyeCamera.default, a 190 degree lens across the image width)."""
    r = SyntheticRenderer(motion, frames, seed, width, height, fx, fy, cx, cy, pitch_roll, nominal_error,
                          camera_model, alpha, beta, xi, fov_deg)
    images = np.empty((frames, height, width, 3), np.uint8)
    depth = np.empty((frames, height, width), np.float32)
    for i in range(frames):
        images[i], depth[i] = r.render(i)
    return SyntheticSequence(images, depth, r.poses, r.K, r.K_nominal, r.stamps_ns / 1e9,
                             motion, list(r.labels), r.stamps_ns.copy(), camera_model, r.valid,
                             r.camera, r.camera_nominal)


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
    # Fisheye: the calib files hold the native (fx, fy, cx, cy); the rest is in calib_fisheye.json.
    write_calib(date_dir / "calib_cam_to_cam.txt", seq.K, (seq.width, seq.height), camera=2)
    if not np.allclose(seq.K_nominal, seq.K):
        write_calib(date_dir / "calib_cam_to_cam_nominal.txt", seq.K_nominal, (seq.width, seq.height), camera=2)
    stamps = seq.stamps_ns if seq.stamps_ns is not None else np.round(seq.stamps * 1e9).astype(np.int64)
    write_timestamps(drive_dir / "image_02" / "timestamps.txt", stamps)
    for i, (img, dep) in enumerate(zip(seq.images, seq.depth)):
        cv2.imwrite(str(img_dir / f"{i:010d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        png = np.clip(np.round(dep * 256.0), 1, 65535).astype(np.uint16)
        cv2.imwrite(str(png_depth / f"{i:010d}.png"), np.where(dep > 0, png, 0).astype(np.uint16))  # 0 = no depth
        np.save(npy_depth / f"{i:010d}.npy", dep)
    np.savetxt(drive_dir / "poses.txt", seq.poses[:, :3, :].reshape(len(seq.poses), 12), fmt="%.9e")
    if seq.camera_model != "pinhole":
        _write_fisheye_calib(seq, date_dir, drive_dir)
    return drive_dir


def _write_fisheye_calib(seq: SyntheticSequence, date_dir: Path, drive_dir: Path) -> None:
    """Fisheye extras (KITTI has no field for them): <date>/calib_fisheye.json with the native truth and nominal
    (the calib files hold only their fx, fy, cx, cy) and <drive>/image_02/valid.png (255 = inside the image circle)."""
    import json
    import cv2

    def native(cam: Any) -> dict:
        return {"model": cam.model, "width": cam.width, "height": cam.height, "fov_deg": cam.fov_deg,
                "params": cam.as_dict()}

    doc = {"depth": "range (metres along the unit ray; 0 outside the image circle)",
           "truth": native(seq.camera), "nominal": native(seq.camera_nominal)}
    (date_dir / "calib_fisheye.json").write_text(json.dumps(doc, indent=2) + "\n")
    cv2.imwrite(str(drive_dir / "image_02" / "valid.png"), seq.valid.astype(np.uint8) * 255)

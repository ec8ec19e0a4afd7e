"""Synthetic driving sequences with exact ground truth: K, per-pixel depth and camera poses.

`generate()` renders a textured street (data/scene.py) along a trajectory (data/motion.py). Same arguments, same
bytes. `write_bag` / `write_kitti` store a sequence as a ROS 2 bag (DESIGN.md §3 topics) or in the KITTI raw layout.

Camera models: pinhole (default), or a fisheye `ucm` | `eucm` | `ds` (core/cameras/fisheye_models.py) rendered through the model's
own unprojection. For a fisheye: depth is the RANGE (metres along the unit ray, what FisheyeModel.unproject pairs
with; the sky / backdrop, textured as if at infinity, reads scene.SKY_RANGE_M = 1000 m), `valid` marks the lens'
image circle (pixels outside it are black with depth 0), K / K_nominal hold the
native (fx, fy, cx, cy) and `camera` / `camera_nominal` the full native cameras; bags carry their `equidistant` fit.

Realism options (all off by default, seeded, and random access: frame i depends on (seed, i) only): `movers` cars
driving along the street (scene.Movers: in depth too, a rigid-scene violation), and `camera_effects` on the image:
motion blur, exposure drift and sensor noise.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np

from selfcal_ros.data.camerainfo import KITTI_K, KITTI_SIZE, camera_info_dict, make_K, perturb_K
from selfcal_ros.data.motion import MOTIONS, make_trajectory
from selfcal_ros.data.texture import TextureAtlas
from selfcal_ros.data.scene import BACKDROP_M, StreetLayout, StreetRenderer, build_layout, make_atlas, make_movers
from selfcal_ros.data.scene import pixel_rays as _pixel_rays  # noqa: F401  (the camera-model hook: rays per pixel)

CAMERA_MODELS = ("pinhole", "ucm", "eucm", "ds")

FRAME_RATE_HZ = 10.0
EPOCH_NS = 1_600_000_000 * 10**9     # first synthetic stamp (2020-09-13 UTC): a plausible, fixed wall-clock time
FRAME_ID = "camera"
EXPOSURE_STEP_FRAMES = 20            # exposure may step at these boundaries (2 s at 10 Hz)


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
    distortion: Any = None           # LensDistortion of a pinhole lens (truth and nominal D alike), None for none
    distortion_nominal: Any = None   # the nominal's D when it differs from the lens' (a wrong k1 to refine)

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
        lens = self.distortion_nominal if nominal and self.distortion_nominal is not None else self.distortion
        return _pinhole_info(self.K_nominal if nominal else self.K, self.width, self.height, frame_id, lens)


def _pinhole_info(K: np.ndarray, width: int, height: int, frame_id: str, distortion: Any) -> dict:
    """CameraInfo plain data of a pinhole camera, with the lens' D when it has one."""
    if distortion is None:
        return camera_info_dict(K, width, height, frame_id)
    return camera_info_dict(K, width, height, frame_id, list(distortion.coeffs), distortion.model)


def default_K(width: int, height: int) -> np.ndarray:
    """The synthetic camera at (width, height): KITTI P_rect_02's rows times width / 1242 and height / 375.

    A definition, not a resize: frames are rendered at (width, height) with this K, so no image is rescaled and
    no scaling rule applies (images that are resized go through `Camera.scaled`, the pixel-centre rule). It keeps
    the tests' synthetic truth where it has always been; docs/DESIGN.md §7 says why."""
    K = np.array(KITTI_K, np.float64)
    K[0] *= width / KITTI_SIZE[0]
    K[1] *= height / KITTI_SIZE[1]
    return K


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
    from selfcal_ros.core.cameras.fisheye import FisheyeCamera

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


def _check_effects(movers: int, noise: float, exposure: float, blur: float) -> None:
    if not 0 <= movers <= 100 or int(movers) != movers:
        raise ValueError(f"movers must be a whole number in [0, 100], got {movers}")
    if not 0 <= noise <= 255:          # also refuses NaN
        raise ValueError(f"noise must be in [0, 255] grey levels, got {noise}")
    if not 0 <= exposure < 1:
        raise ValueError(f"exposure must be in [0, 1) (a fraction of the gain), got {exposure}")
    if not 0 <= blur <= 200:
        raise ValueError(f"blur must be in [0, 200] pixels, got {blur}")


def exposure_gain(seed: int, index: int, amp: float) -> float:
    """Global gain of frame `index`, within [1 - amp, 1 + amp]: a smooth drift of +-0.6 amp (a 6-15 s sine whose
    phase wanders with a 10-25 s one: irregular, yet spanning its range every cycle; at most 0.12 amp per frame)
    plus a level up to +-0.4 amp that may step every EXPOSURE_STEP_FRAMES (auto-exposure jumps)."""
    rng = np.random.default_rng([seed, 21])
    p1, p2, ph1, ph2 = rng.uniform(6.0, 15.0), rng.uniform(10.0, 25.0), *rng.uniform(0, 2 * np.pi, 2)
    t = index / FRAME_RATE_HZ
    drift = 0.6 * float(np.sin(2 * np.pi * t / p1 + ph1 + 1.5 * np.sin(2 * np.pi * t / p2 + ph2)))
    block = np.random.default_rng([seed, 22, index // EXPOSURE_STEP_FRAMES])
    step = block.uniform(-0.4, 0.4) if block.uniform() < 0.3 else 0.0
    return 1.0 + amp * (drift + step)


def blur_kernel(length: float, direction: tuple[float, float] = (1.0, 0.0)) -> np.ndarray:
    """Motion-blur kernel: a line `length` px long along direction (du, dv), anti-aliased (bilinear splats).

    Returns (n, n) float32 summing to 1, n odd (centred)."""
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    c = int(np.ceil(length / 2)) + 1
    s = np.linspace(-length / 2, length / 2, max(2, int(np.ceil(4 * length)) + 1))
    x, y = c + s * d[0], c + s * d[1]
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    k = np.zeros((2 * c + 1, 2 * c + 1), np.float64)
    for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(k, (y0 + dy, x0 + dx), w)
    return (k / k.sum()).astype(np.float32)


def camera_effects(image: np.ndarray, seed: int, index: int, noise: float = 0.0, exposure: float = 0.0,
                   blur: float = 0.0, blur_dir: tuple[float, float] = (1.0, 0.0)) -> np.ndarray:
    """What a real camera adds to rendered frame `index`, in the order light meets it: motion blur (`blur` px along
    blur_dir), exposure gain (`exposure_gain`), Gaussian sensor noise (`noise` grey levels std per pixel and channel,
    seeded from (seed, index)), then one rounding and saturation.

    image (H, W, 3) uint8 -> (H, W, 3) uint8; with every effect 0 the input itself, untouched."""
    if noise == 0 and exposure == 0 and blur == 0:
        return image
    img = image.astype(np.float32)
    if blur > 0:
        img = cv2.filter2D(img, -1, blur_kernel(blur, blur_dir), borderType=cv2.BORDER_REFLECT)
    if exposure > 0:
        img *= np.float32(exposure_gain(seed, index, exposure))
    if noise > 0:
        img += np.float32(noise) * np.random.default_rng([seed, 20, index]).standard_normal(img.shape, np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


@lru_cache(maxsize=2)
def _atlas(seed: int) -> TextureAtlas:
    # Textures cost ~0.5 s and 30 MB; cached so repeated generate() calls with one seed are cheap (read-only).
    return make_atlas(seed)


@lru_cache(maxsize=4)
def _layout(seed: int, z_lo: float, z_hi: float) -> StreetLayout:
    return build_layout(seed, z_lo, z_hi, _atlas(seed))


class SyntheticRenderer:
    """Trajectory + scene for one seed: `frames()` yields (stamp_ns, image, depth) one frame at a time, so long
    sequences can be written without holding them in memory.

    movers: number of cars driving along the street (scene.make_movers; in the depth too); noise (grey levels std),
    exposure (gain fraction, < 1), blur (px): `camera_effects`. All 0 = the plain renderer, byte for byte."""

    def __init__(self, motion: str = "turns", frames: int = 40, seed: int = 0, width: int = 640, height: int = 192,
                 fx: float | None = None, fy: float | None = None, cx: float | None = None, cy: float | None = None,
                 pitch_roll: float = 0.3, nominal_error: float = 0.0, camera_model: str = "pinhole",
                 alpha: float | None = None, beta: float | None = None, xi: float | None = None,
                 fov_deg: float = 190.0, movers: int = 0, noise: float = 0.0, exposure: float = 0.0,
                 blur: float = 0.0, distortion: Any = None, distortion_nominal: Any = None):
        _check(motion, frames, width, height, pitch_roll, nominal_error)
        _check_effects(movers, noise, exposure, blur)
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
        self.seed, self.noise, self.exposure, self.blur = int(seed), float(noise), float(exposure), float(blur)
        self.movers = make_movers(int(seed), int(movers), np.arange(frames) / FRAME_RATE_HZ, z) if movers else None
        if distortion is not None and camera_model != "pinhole":
            raise ValueError("a plumb_bob / rational_polynomial lens is for camera_model pinhole")
        self.distortion = distortion
        self.distortion_nominal = distortion_nominal    # the nominal camera_info's D, when it is not the lens'
        if camera_model == "pinhole" and distortion is not None:
            # The lens' own rays per raw pixel; boxes (movers) are bounded through its projection (which bounds
            # them while the lens' radial profile is monotonic over the view, as for k1 -0.28, k2 0.07).
            K = self.K
            self.renderer = StreetRenderer(_layout(int(seed), z_lo, z_hi), K, width, height,
                                           rays=distortion.rays(K, width, height),
                                           project=lambda X: distortion.project(X.T, K).T, movers=self.movers)
        elif camera_model == "pinhole":
            self.renderer = StreetRenderer(_layout(int(seed), z_lo, z_hi), self.K, width, height,
                                           movers=self.movers)
        else:
            rays, self.valid = self.camera.rays()
            # Outside the image circle any finite unit ray will do: those pixels are blacked out after rendering.
            bad = ~np.isfinite(rays).all(axis=0) | (np.linalg.norm(rays, axis=0) < 0.5)
            rays[:, bad] = np.array([0.0, 0.0, 1.0])[:, None]
            self.renderer = StreetRenderer(_layout(int(seed), z_lo, z_hi), self.K, width, height, rays=rays,
                                           wide=True, movers=self.movers)
        self.stamps_ns = EPOCH_NS + np.arange(frames, dtype=np.int64) * int(1e9 / FRAME_RATE_HZ)

    def __len__(self) -> int:
        return len(self.poses)

    def render(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame i: (image (H, W, 3) uint8, depth (H, W) float32; fisheye: range, black / 0 outside `valid`)."""
        image, depth = self.renderer.render(self.poses[i], i / FRAME_RATE_HZ)
        image = camera_effects(image, self.seed, i, self.noise, self.exposure, self.blur,
                               self.blur_direction(i) if self.blur else (1.0, 0.0))
        if self.valid is not None:
            image[~self.valid] = 0
            depth[~self.valid] = 0.0
        return image, depth

    def blur_direction(self, i: int) -> tuple[float, float]:
        """Image direction (du, dv) of the rotational flow at the principal point over the step into frame i (frame
        0: the first step); horizontal where the camera does not rotate (straight, stationary)."""
        j = i if i > 0 else min(1, len(self) - 1)
        if j > 0:
            d = self.poses[j][:3, :3].T @ self.poses[j - 1][:3, :3][:, 2]    # frame j-1's optical axis, in frame j
            du, dv = self.K[0, 0] * d[0] / d[2], self.K[1, 1] * d[1] / d[2]
            if np.hypot(du, dv) > 1e-3:
                return float(du), float(dv)
        return 1.0, 0.0

    def camera_info(self, nominal: bool = True, frame_id: str = FRAME_ID) -> dict:
        """CameraInfo plain data of the nominal or true camera (fisheye: its equidistant fit)."""
        if self.camera_model != "pinhole":
            return _equidistant_info(self.camera_nominal if nominal else self.camera, frame_id)
        lens = self.distortion_nominal if nominal and self.distortion_nominal is not None else self.distortion
        return _pinhole_info(self.K_nominal if nominal else self.K, self.width, self.height, frame_id, lens)

    def frames(self) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        for i in range(len(self)):
            yield (int(self.stamps_ns[i]), *self.render(i))


def generate(motion: str = "turns", frames: int = 40, seed: int = 0, width: int = 640, height: int = 192,
             fx: float | None = None, fy: float | None = None, cx: float | None = None, cy: float | None = None,
             pitch_roll: float = 0.3, nominal_error: float = 0.0, camera_model: str = "pinhole",
             alpha: float | None = None, beta: float | None = None, xi: float | None = None,
             fov_deg: float = 190.0, movers: int = 0, noise: float = 0.0, exposure: float = 0.0,
             blur: float = 0.0, distortion: Any = None) -> SyntheticSequence:
    """Render a whole sequence into memory (N x H x W x 3 bytes + 4 N H W bytes of depth).

    camera_model pinhole | ucm | eucm | ds; alpha, beta, xi, fov_deg: fisheye shape and lens field of view
    (defaults: FisheyeCamera.default, a 190 degree lens across the image width); movers, noise, exposure, blur: the
    realism options of SyntheticRenderer (0 = off); distortion: a LensDistortion for a pinhole lens (raw, distorted
    frames; the depth is z-depth along each raw pixel's ray)."""
    r = SyntheticRenderer(motion, frames, seed, width, height, fx, fy, cx, cy, pitch_roll, nominal_error,
                          camera_model, alpha, beta, xi, fov_deg, movers, noise, exposure, blur, distortion)
    images = np.empty((frames, height, width, 3), np.uint8)
    depth = np.empty((frames, height, width), np.float32)
    for i in range(frames):
        images[i], depth[i] = r.render(i)
    return SyntheticSequence(images, depth, r.poses, r.K, r.K_nominal, r.stamps_ns / 1e9,
                             motion, list(r.labels), r.stamps_ns.copy(), camera_model, r.valid,
                             r.camera, r.camera_nominal, r.distortion)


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

"""Build clips from each kind of training data: the synthetic generator, KITTI raw + split file, ROS 2 bags."""
from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np

from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.data.clips import ArrayClip, Clip, all_centers, gap_free_centers, resize_rgb
from selfcal_ros.errors import UserError


def parse_int_list(text: str) -> list[int]:
    """'0-3,7,10-11' -> [0, 1, 2, 3, 7, 10, 11] (non-negative seed lists on the command line)."""
    out: list[int] = []
    try:
        for part in filter(None, (p.strip() for p in text.split(","))):
            a, _, b = part.partition("-")
            out.extend(range(int(a), int(b) + 1) if b else [int(a)])
    except ValueError:
        raise UserError(f"cannot read the integer list {text!r} (use e.g. 0-9,20)") from None
    if not out:
        raise UserError(f"the integer list {text!r} is empty")
    return out


def synthetic_clips(motions: Iterable[str], seeds: Iterable[int], frames: int, width: int, height: int,
                    nominal_error: float = 0.0, pitch_roll: float = 0.3, camera_model: str = "pinhole") -> list[Clip]:
    """One generated sequence per (motion, seed), rendered straight at (width, height) with exact depth.

    camera_model ucm | eucm | ds renders a fisheye (core/cameras/fisheye_models.py): its clips carry FisheyeCamera nominal and
    truth, and the depth is the range along the ray."""
    from selfcal_ros.data.synthetic import generate

    clips: list[Clip] = []
    for motion in motions:
        for seed in seeds:
            try:
                seq = generate(motion=motion, frames=frames, seed=seed, width=width, height=height,
                               pitch_roll=pitch_roll, nominal_error=nominal_error, camera_model=camera_model)
            except ValueError as e:
                raise UserError(f"synthetic data: {e}") from None
            fisheye = camera_model != "pinhole"
            clips.append(ArrayClip(name=f"synthetic-{motion}-{seed}",
                                   camera=seq.camera_nominal if fisheye else PinholeCamera.from_K(seq.K_nominal, width,
                                                                                                  height),
                                   truth=seq.camera if fisheye else PinholeCamera.from_K(seq.K, width, height),
                                   centers=all_centers(len(seq.images)), native_size=(width, height),
                                   images=seq.images, depths=seq.depth, poses=seq.poses))
    return clips


def bag_clips(paths: Iterable[str | Path], width: int, height: int, max_gap_s: float = 0.5,
              camera_model: str = "pinhole") -> list[Clip]:
    """Every image of each bag, resized to (width, height) while reading (memory stays ~W*H*3 per frame).

    K comes from the bag's /camera/camera_info (None-safe: the caller may give --nominal instead); the truth
    from /ground_truth/camera_info when the bag has it. camera_model ucm | eucm | ds converts an `equidistant`
    camera_info into that model (cameras.registry.camera_from_info); a pinhole run refuses one.
    """
    from selfcal_ros.core.cameras.registry import camera_from_info
    from selfcal_ros.data import bags

    clips: list[Clip] = []
    for path in paths:
        path = Path(path)
        if not path.exists():
            raise UserError(f"bag not found: {path}")
        stamps, images, native = [], [], None
        for frame in bags.read_frames(path):
            native = native or (frame.image.shape[1], frame.image.shape[0])
            stamps.append(frame.stamp)
            images.append(resize_rgb(frame.image, width, height))
        if len(images) < 3:
            raise UserError(f"bag {path} has {len(images)} images on {bags.IMAGE_TOPIC}; a triplet needs 3")
        info = bags.read_camera_info(path)
        truth_info = bags.read_camera_info(path, topic=bags.TRUTH_TOPIC)
        # Cameras stay at the bag's image size; clips scale them to whatever size they are asked for.
        if camera_model == "pinhole" and (info or {}).get("distortion_model") == "equidistant":
            raise UserError(f"bag {path} has an equidistant (fisheye) camera_info: train it with --camera-model "
                            "ucm, eucm or ds")
        camera = camera_from_info(info, camera_model) if info else None
        truth = camera_from_info(truth_info, camera_model) if truth_info else None
        centers = gap_free_centers(np.asarray(stamps), max_gap_s)
        if not centers:
            raise UserError(f"bag {path}: no three consecutive images within {max_gap_s} s of each other")
        clips.append(ArrayClip(name=path.name, camera=camera, truth=truth, centers=centers, native_size=native,
                               images=np.stack(images)))
    return clips

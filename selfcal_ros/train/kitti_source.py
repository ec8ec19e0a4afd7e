"""KITTI raw root + split file -> clips (one per drive and camera), every image checked before training."""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import cv2

from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.data.clips import FileClip
from selfcal_ros.data.kitti import camera_at_image_size, camera_intrinsics, load_split, read_calib
from selfcal_ros.errors import UserError

_EXTS = (".png", ".jpg")  # eigen_zhou users often convert to jpg, as Monodepth2 suggests


def _find_image(root: Path, folder: str, camera: int, frame: int) -> Path | None:
    base = root / folder / f"image_0{camera}" / "data" / f"{frame:010d}"
    return next((base.with_suffix(e) for e in _EXTS if base.with_suffix(e).is_file()), None)


def _camera(root: Path, folder: str, camera: int, sample: Path) -> PinholeCamera:
    """K of `camera` from <root>/<date>/calib_cam_to_cam.txt, at the size the images really have."""
    calib = Path(root) / folder.split("/")[0] / "calib_cam_to_cam.txt"
    if not calib.is_file():
        raise UserError(f"KITTI calibration not found: {calib}")
    K, size = camera_intrinsics(read_calib(calib), camera, str(calib))
    img = cv2.imread(str(sample), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise UserError(f"cannot read image {sample}")
    return camera_at_image_size(K, size, img.shape[1], img.shape[0])


def kitti_clips(root: str | Path, split: str | Path, part: str = "train", depth_source=None,
                neighbours: bool = True) -> list[FileClip]:
    """Clips for every split line (the target frame, and both neighbours when `neighbours`: training needs them,
    evaluation does not).

    split: a file path or a shipped split name (eigen_zhou -> its train_files.txt; eigen -> test_files.txt).
    depth_source: optional callable(root, folder, camera, frame, (W, H)) -> (H, W) depth for evaluation.
    """
    root = Path(root)
    if not root.is_dir():
        raise UserError(f"KITTI root not found: {root}")
    if any(c in str(split) for c in "/\\.") and not Path(split).is_file():  # a path, not a shipped name
        raise UserError(f"split file not found: {split}")
    entries = load_split(split, part)
    if not entries:
        raise UserError(f"split {split} is empty")
    groups: dict[tuple[str, int], list[int]] = defaultdict(list)
    for e in entries:
        groups[(e.folder, e.camera)].append(e.frame)
    clips = []
    for (folder, camera), centers in sorted(groups.items()):
        paths: dict[int, Path] = {}
        for t in centers:
            for j in ((t - 1, t, t + 1) if neighbours else (t,)):
                if j not in paths:
                    found = _find_image(root, folder, camera, j)
                    if found is None:
                        raise UserError(f"missing image {root / folder}/image_0{camera}/data/{j:010d}.png "
                                        f"(split {split}, frame {t})")
                    paths[j] = found
        cam = _camera(root, folder, camera, paths[centers[0]])
        depth_fn = None
        if depth_source is not None:
            depth_fn = _DepthFn(depth_source, root, folder, camera, (cam.width, cam.height))
        clips.append(FileClip(name=f"{folder}/image_0{camera}", camera=cam, truth=cam, centers=sorted(centers),
                              native_size=(cam.width, cam.height), paths=paths, depth_fn=depth_fn))
    return clips


class _DepthFn:
    """Picklable frame -> GT depth adaptor (loader workers)."""

    def __init__(self, source, root: Path, folder: str, camera: int, size: tuple[int, int]):
        self.source, self.root, self.folder, self.camera, self.size = source, root, folder, camera, size

    def __call__(self, frame: int):
        return self.source(self.root, self.folder, self.camera, frame, self.size)

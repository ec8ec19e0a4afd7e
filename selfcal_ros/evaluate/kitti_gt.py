"""KITTI ground-truth depth: velodyne points projected into a rectified camera (the Eigen protocol's GT).

Chain: velodyne -> camera 0 (calib_velo_to_cam R, T) -> rectified (R_rect_00) -> image N (P_rect_0N).
The depth stored is the point's z in the rectified camera (P_rect's last row is [0 0 1 0]); where two points hit
one pixel the nearer wins. Pixel centres at integer coordinates (OpenCV/ROS), so a point lands at round(u, v).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from selfcal_ros.data.kitti import read_calib
from selfcal_ros.errors import UserError


def velo_to_image(calib_dir: Path, camera: int) -> np.ndarray:
    """(3, 4) matrix taking homogeneous velodyne points to homogeneous pixels of rectified camera `camera`."""
    cam = read_calib(calib_dir / "calib_cam_to_cam.txt")
    velo = read_calib(calib_dir / "calib_velo_to_cam.txt")
    try:
        T = np.eye(4)
        T[:3, :3] = velo["R"].reshape(3, 3)
        T[:3, 3] = velo["T"].reshape(3)
        R_rect = np.eye(4)
        R_rect[:3, :3] = cam["R_rect_00"].reshape(3, 3)
        P = cam[f"P_rect_0{camera}"].reshape(3, 4)
    except (KeyError, ValueError) as e:
        raise UserError(f"{calib_dir}: calibration lacks {e} for velodyne ground truth") from None
    return P @ R_rect @ T


def project_velodyne(points: np.ndarray, P: np.ndarray, width: int, height: int) -> np.ndarray:
    """points (N, >=3) velodyne xyz[...], P (3, 4) -> (height, width) float32 depth, 0 where no point."""
    pts = points[points[:, 0] > 0, :3]  # in front of the sensor
    uvw = np.c_[pts, np.ones(len(pts))] @ P.T
    z = uvw[:, 2]
    keep = z > 1e-3
    u = np.round(uvw[keep, 0] / z[keep]).astype(np.int64)
    v = np.round(uvw[keep, 1] / z[keep]).astype(np.int64)
    z = z[keep]
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    u, v, z = u[inside], v[inside], z[inside]
    depth = np.full(height * width, np.inf)
    np.minimum.at(depth, v * width + u, z)  # nearest point per pixel
    depth[np.isinf(depth)] = 0.0
    return depth.reshape(height, width).astype(np.float32)


def velodyne_depth(root: Path, folder: str, camera: int, frame: int, size: tuple[int, int]) -> np.ndarray:
    """GT depth (H, W) of one split frame from <root>/<folder>/velodyne_points/data/<frame>.bin."""
    path = Path(root) / folder / "velodyne_points" / "data" / f"{frame:010d}.bin"
    if not path.is_file():
        raise UserError(f"no velodyne ground truth {path} (give --gt-depths NPZ or use --data synthetic)")
    pts = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    return project_velodyne(pts, velo_to_image(Path(root) / folder.split("/")[0], camera), *size)


class NpzDepths:
    """Monodepth2-style gt_depths.npz ("data": one (H, W) map per split line, in split order)."""

    def __init__(self, path: str | Path, entries: list):
        path = Path(path)
        if not path.is_file():
            raise UserError(f"ground-truth depth file not found: {path}")
        # Monodepth2 stores maps of several sizes as an object array, which needs pickle: the user's own file.
        data = np.load(path, allow_pickle=True)["data"] if path.suffix == ".npz" else None
        if data is None or len(data) != len(entries):
            raise UserError(f"{path}: expected {len(entries)} depth maps under 'data'")
        self.maps = {(e.folder, e.camera, e.frame): data[i] for i, e in enumerate(entries)}

    def __call__(self, root: Path, folder: str, camera: int, frame: int, size: tuple[int, int]) -> np.ndarray:
        return np.asarray(self.maps[(folder, camera, frame)], dtype=np.float32)

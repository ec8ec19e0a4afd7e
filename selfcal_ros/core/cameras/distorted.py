"""Lens distortion of a pinhole camera, as a ROS CameraInfo carries it: `plumb_bob` and `rational_polynomial`.

A ROS camera publishes its raw, distorted image with CameraInfo D. The calibrator learns K under a held D: the
tracks stay in raw pixels (KLT runs on the raw image), and every solve sees them undistorted with the K it starts
from, so the K and D it publishes belong together. Distortion acts on normalised coordinates (x = K^-1 p), so
undistorting needs a K: a round uses its warm start, and across rounds K and the undistortion agree at the
fixed point. Pure numpy + OpenCV (OpenCV's coefficient order is ROS's: k1 k2 p1 p2 k3 [k4 k5 k6]).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.cameras.base import Camera
from selfcal_ros.errors import UserError

# CameraInfo distortion_model -> number of D coefficients the model has
MODELS = {"plumb_bob": 5, "rational_polynomial": 8}
# OpenCV's default of 5 fixed-point iterations leaves 0.25 px at the corners of a k1 = -0.28 lens (measured at
# 640x192); this converges to 1e-12 px.
_UNDISTORT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


@dataclass(frozen=True)
class LensDistortion:
    """model: a key of MODELS; coeffs: its D, in the CameraInfo order."""
    model: str
    coeffs: tuple[float, ...]

    @classmethod
    def from_camera_info(cls, info: dict) -> LensDistortion | None:
        """CameraInfo plain data -> its distortion, or None for none (an empty or all-zero D).

        UserError (one line) for a model the pinhole calibrator does not support or a D of the wrong length."""
        model = str(info.get("distortion_model") or "plumb_bob")
        d = [float(x) for x in (info.get("d") or [])]
        if not any(d):
            return None
        if model not in MODELS:
            raise UserError(f"distortion_model {model!r} is not supported with camera_model pinhole (supported: "
                            f"{', '.join(MODELS)}; a fisheye needs camera_model ucm, eucm or ds)")
        if len(d) != MODELS[model]:
            raise UserError(f"distortion_model {model} needs {MODELS[model]} D coefficients, got {len(d)}")
        if not all(np.isfinite(d)):
            raise UserError(f"distortion D must be finite, got {d}")
        return cls(model, tuple(d))

    @property
    def cv(self) -> np.ndarray:
        """(5,) or (8,) float64: the coefficients as OpenCV takes them."""
        return np.asarray(self.coeffs, np.float64)

    def undistort(self, pts: np.ndarray, K: np.ndarray) -> np.ndarray:
        """(N, 2) raw pixels -> (N, 2) pixels of the undistorted pinhole camera with the same K (3, 3)."""
        if len(pts) == 0:
            return np.zeros((0, 2), np.float64)
        src = np.asarray(pts, np.float64).reshape(-1, 1, 2)
        return cv2.undistortPoints(src, K, self.cv, None, K, criteria=_UNDISTORT).reshape(-1, 2)

    def distort(self, pts: np.ndarray, K: np.ndarray) -> np.ndarray:
        """(N, 2) undistorted pinhole pixels -> (N, 2) raw pixels (the lens applied), for the same K (3, 3)."""
        if len(pts) == 0:
            return np.zeros((0, 2), np.float64)
        x = np.linalg.solve(K, np.c_[np.asarray(pts, np.float64), np.ones(len(pts))].T).T
        return self.project(x, K)

    def project(self, X: np.ndarray, K: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points (z > 0) -> (N, 2) raw pixels."""
        out, _ = cv2.projectPoints(np.asarray(X, np.float64).reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K,
                                   self.cv)
        return out.reshape(-1, 2)

    def rays(self, K: np.ndarray, width: int, height: int) -> np.ndarray:
        """(3, H, W) float32 z = 1 rays of every raw pixel centre (what the renderer casts for this lens)."""
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        src = np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2)
        x = cv2.undistortPoints(src, K, self.cv, criteria=_UNDISTORT).reshape(-1, 2)
        return np.stack([x[:, 0], x[:, 1], np.ones(len(x))]).reshape(3, height, width).astype(np.float32)


    def radial(self, r2: np.ndarray) -> np.ndarray:
        """The radial factor at squared normalised radii r2 (OpenCV: (1 + k1 r^2 + k2 r^4 + k3 r^6), over
        (1 + k4 r^2 + k5 r^4 + k6 r^6) for rational_polynomial)."""
        c = self.coeffs
        num = 1 + r2 * (c[0] + r2 * (c[1] + r2 * c[4]))
        if self.model != "rational_polynomial":
            return num
        return num / (1 + r2 * (c[5] + r2 * (c[6] + r2 * c[7])))

    def fold_radius(self, limit: float = 3.0) -> float:
        """The normalised radius where the radial map folds over: where r x factor(r^2) stops growing (KITTI raw
        camera 2's k3 lens: 1.21), or `limit` when it grows all the way there. Beyond it the polynomial no longer
        describes a lens (a raw radius there has two preimages)."""
        r = np.linspace(0.0, limit, 3001)
        down = np.nonzero(np.diff(r * self.radial(r * r)) <= 0.0)[0]
        return float(r[down[0]]) if len(down) else limit

    def two_term(self, r_max: float) -> LensDistortion:
        """The plumb_bob lens with only k1, k2 (p1, p2 kept) whose radial factor is closest to this one's over
        normalised radii up to r_max, by the pixel displacement (r x factor) in least squares: what GTSAM's
        Cal3DS2 can hold of a k3 or rational lens."""
        r = np.linspace(0.0, r_max, 64)[1:]
        A = np.stack([r ** 3, r ** 5], 1)
        k12 = np.linalg.lstsq(A, r * (self.radial(r * r) - 1.0), rcond=None)[0]
        return LensDistortion("plumb_bob", (float(k12[0]), float(k12[1]), *self.coeffs[2:4], 0.0))

    def with_radial(self, k1: float, k2: float) -> LensDistortion:
        """The same lens with k1, k2 replaced (what refine_distortion estimates; the rest of D is held)."""
        return LensDistortion(self.model, (float(k1), float(k2), *self.coeffs[2:]))


NO_LENS = LensDistortion("plumb_bob", (0.0,) * 5)    # refine_distortion's start when the nominal has no D
LENS_PARAMS = ("k1", "k2")


def _rim(width: int, height: int) -> np.ndarray:
    """(8, 2) the image's corners and edge midpoints (pixel centres): where radial distortion is largest."""
    u, v = (0.0, 0.5 * (width - 1), width - 1.0), (0.0, 0.5 * (height - 1), height - 1.0)
    return np.array([(a, b) for a in u for b in v if (a, b) != (u[1], v[1])], np.float64)


def _rim_rays(camera: PinholeCamera, lens: LensDistortion | None, rim: np.ndarray) -> np.ndarray:
    """(N, 2) raw pixels of `camera` -> (N, 2) undistorted normalised coordinates through `lens` (None: none)."""
    und = rim if lens is None else lens.undistort(rim, camera.K)
    return np.linalg.solve(camera.K, np.c_[und, np.ones(len(und))].T).T[:, :2]


def rim_radius(camera: PinholeCamera, lens: LensDistortion | None) -> float:
    """The largest undistorted normalised radius of the image's corners through `lens` at `camera`'s K."""
    w, h = camera.width, camera.height
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
    return float(np.hypot(*_rim_rays(camera, lens, corners).T).max())


@dataclass(frozen=True)
class DistortedPinhole(PinholeCamera):
    """A pinhole K with the lens D of its raw image, where k1 and k2 are estimated (refine_distortion) and the
    rest of D rides along. D acts on normalised coordinates, so it is the same at every image size. For the gate,
    k1 and k2 are shape parameters: measured by the pixels they move the image by (`shape_distance_px`)."""
    lens: LensDistortion = NO_LENS

    @classmethod
    def of(cls, cam: PinholeCamera, lens: LensDistortion) -> DistortedPinhole:
        return cls(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, lens)

    @property
    def pinhole(self) -> PinholeCamera:
        return PinholeCamera(self.width, self.height, self.fx, self.fy, self.cx, self.cy)

    @property
    def without_lens(self) -> PinholeCamera:
        return self.pinhole

    def as_dict(self) -> dict[str, float]:
        return {**super().as_dict(), "k1": self.lens.coeffs[0], "k2": self.lens.coeffs[1]}

    def with_values(self, values: dict[str, float]) -> DistortedPinhole:
        lens = self.lens.with_radial(values.get("k1", self.lens.coeffs[0]), values.get("k2", self.lens.coeffs[1]))
        return DistortedPinhole.of(self.pinhole.with_values(values), lens)

    def scaled(self, width: int, height: int) -> DistortedPinhole:
        return DistortedPinhole.of(self.pinhole.scaled(width, height), self.lens)

    def cropped(self, x0: int, y0: int, width: int, height: int) -> DistortedPinhole:
        return DistortedPinhole.of(self.pinhole.cropped(x0, y0, width, height), self.lens)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points (N, 3) numpy -> (raw pixels (N, 2) through the lens, valid (N,): z > 0)."""
        X = np.asarray(points, np.float64)
        return self.lens.project(X, self.K), X[:, 2] > 1e-3

    def unproject(self, pix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """raw pixels (N, 2) numpy -> (z = 1 rays (N, 3) of the undistorted camera, valid (N,))."""
        und = self.lens.undistort(np.asarray(pix, np.float64), self.K)
        rays = np.linalg.solve(self.K, np.c_[und, np.ones(len(und))].T).T
        return rays, np.isfinite(rays).all(1)

    def jacobian(self, points: np.ndarray, step: float = 1e-6) -> np.ndarray:
        """(N, 2, 6) d raw pixel / d (fx, fy, cx, cy, k1, k2), numeric (the lens bends the pinhole's)."""
        return Camera.jacobian(self, points, step)

    def shape_distance_px(self, other: PinholeCamera) -> float:
        """Largest pixel distance, over the image's corners and edge midpoints, between where this lens and
        `other`'s (at this camera's K) put the same rays: what the change of D alone does to the image."""
        lens_b = other.lens
        if lens_b == self.lens:
            return 0.0
        rim, K = _rim(self.width, self.height), self.K
        und = self.lens.undistort(rim, K)
        moved = lens_b.distort(und, K) if lens_b is not None else und
        return float(np.linalg.norm(moved - rim, axis=1).max())

    def radial_sigma_px(self, cov: np.ndarray) -> float:
        """1-sigma (px) of the radial displacement at the image rim for a (2, 2) covariance of (k1, k2):
        at an undistorted normalised radius r the displacement is f r (dk1 r^2 + dk2 r^4)."""
        x = _rim_rays(self, self.lens, _rim(self.width, self.height))
        r2 = np.sum(x * x, 1)
        g = np.stack([r2, r2 * r2], 1)                                   # d(radial factor) / d(k1, k2)
        lever = np.hypot(self.fx * x[:, 0], self.fy * x[:, 1])          # px per unit of the radial factor
        var = np.einsum("ni,ij,nj->n", g, np.asarray(cov, np.float64), g)
        return float(np.max(lever * np.sqrt(np.maximum(var, 0.0))))


__all__ = ["DistortedPinhole", "LENS_PARAMS", "LensDistortion", "MODELS", "NO_LENS", "rim_radius"]

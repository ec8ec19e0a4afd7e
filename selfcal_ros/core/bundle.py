"""Sparse three-view bundle adjustment of a shared camera over keyframe triplets (numpy, Levenberg-Marquardt).

Why (measured, synthetic turns, 15 % wrong nominal, bundled model): the photometric fine-tuning with free poses
ends 0.2-6 % off in fx depending on the seed, because the loss is shallow in fx (a focal error trades against
rotation, and per-pixel depth errors tilt the valley). Here the learned depth is only a prior: every tracked corner
of a triplet's middle frame has its own free depth, the two relative poses are free, and K is shared by all
triplets. The reprojection error of corners tracked into both neighbours then pins fx through the perspective part
of the rotational flow, and a depth error no longer moves K (true depth instead of the net's did not help: the
remaining error is tracking noise, which more triplets and a finer tracking resolution average down).

Unknowns per triplet: the poses T_prev_cur, T_next_cur (left-multiplied rotation updates, translation) and one log
depth per corner; shared: log f (fx and fy together under the aspect tie, else log fx and log fy), the free
principal-point coordinates and, for a fisheye (ucm / eucm / ds), its free shape parameters. Each point's depth is
eliminated in closed form, then each triplet's poses (Schur complements), so an iteration costs O(points) plus a
12x12 solve per triplet. The pinhole Jacobians are analytic; a fisheye's come from its camera model
(core/bundle_fisheye.py), where the depth is the range along the unit ray.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import cv2
import numpy as np

from selfcal_ros.core.cameras.models import PARAM_NAMES
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.pose_init import MIN_POINTS, pnp_inliers

# (tracks, camera parameters (P,), R (2, 3, 3), t (2, 3), log depth (N,), jac, need) -> r (N, 4), ok (N, 4), and with
# jac d/dlog depth (N, 4), d/d(pose) (N, 4, 12), d/d(parameters) (N, 4, P) (columns outside `need` may stay zero)
ResidualFn = Callable[..., tuple]


@dataclass(eq=False)
class Tracks:
    """One triplet's corners at the tracking resolution, and its bundle state (updated in place).

    p (N, 2) corners in the middle frame; q (2, N, 2) the same corners tracked into (prev, next);
    log_depth0 (N,) log depth prior (the frozen depth net; z-depth, or a fisheye's range); R (2, 3, 3), t (2, 3)
    T_src_cur for (prev, next); log_depth (N,) current log depth."""
    p: np.ndarray
    q: np.ndarray
    log_depth0: np.ndarray
    R: np.ndarray
    t: np.ndarray
    log_depth: np.ndarray

    def __len__(self) -> int:
        return len(self.p)

    def copy(self) -> Tracks:
        """The same corners with their own copy of the state (to fit them to another camera)."""
        return Tracks(self.p, self.q, self.log_depth0, self.R.copy(), self.t.copy(), self.log_depth.copy())


@dataclass(frozen=True)
class BundleResult:
    camera: Any            # PinholeCamera or FisheyeCamera at the tracking resolution
    cost: float            # robust reprojection cost per residual (px^2 scale) after the last accepted step
    iterations: int
    points: int
    rotation_deg: np.ndarray   # (2,) mean |pitch|, |yaw| per keyframe step over the triplets, degrees
    std: dict[str, float]      # 1-sigma of each free parameter (px; the focal's relative; "f" when tied)

    @property
    def K(self) -> np.ndarray:
        return self.camera.K

    def std_relative_to_fx(self) -> dict[str, float]:
        """The 1-sigmas per parameter name as the gate takes them: focal lengths relative, the rest px / fx."""
        fx = float(self.camera.fx)
        out = {n: v if n in ("fx", "fy") else v / fx for n, v in self.std.items() if n != "f"}
        return {**out, **({"fx": self.std["f"], "fy": self.std["f"]} if "f" in self.std else {})}


_LK = dict(winSize=(15, 15), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))


def _track_into(grey_a: np.ndarray, grey_b: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """pts (N, 1, 2) float32 in a -> (N, 2) positions in b, (N,) ok (forward-backward error < 0.3 px)."""
    fwd, ok1, _ = cv2.calcOpticalFlowPyrLK(grey_a, grey_b, pts, None, **_LK)
    back, ok2, _ = cv2.calcOpticalFlowPyrLK(grey_b, grey_a, fwd, None, **_LK)
    ok = (ok1[:, 0] == 1) & (ok2[:, 0] == 1) & (np.linalg.norm((back - pts)[:, 0], axis=1) < 0.3)
    return fwd[:, 0].astype(np.float64), ok


def sample_bilinear(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """image (h, w) float, xy (N, 2) pixel coordinates of that image -> (N,) values (edge-clamped)."""
    h, w = image.shape
    x = np.clip(xy[:, 0], 0, w - 1)
    y = np.clip(xy[:, 1], 0, h - 1)
    x0, y0 = np.minimum(x.astype(int), w - 2).clip(0), np.minimum(y.astype(int), h - 2).clip(0)
    fx, fy = x - x0, y - y0
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    return ((1 - fy) * ((1 - fx) * image[y0, x0] + fx * image[y0, x1])
            + fy * ((1 - fx) * image[y1, x0] + fx * image[y1, x1]))


def tracked_corners(greys: tuple[np.ndarray, np.ndarray, np.ndarray], depth: np.ndarray, max_points: int = 300,
                    mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Corners of the middle frame tracked into both neighbours -> (p (N, 2), q (2, N, 2), depth at p (N,)), or
    None when fewer than MIN_POINTS survive. depth (h, w) of cur at any size (sampled bilinearly, scaled to the
    tracking pixels); mask (H, W) uint8: where corners may be taken (a fisheye's image circle)."""
    prev, cur, nxt = greys
    pts = cv2.goodFeaturesToTrack(cur, max_points, 0.01, 5, blockSize=5, mask=mask)
    if pts is None or len(pts) < MIN_POINTS:
        return None
    qp, okp = _track_into(cur, prev, pts)
    qn, okn = _track_into(cur, nxt, pts)
    p = pts[:, 0].astype(np.float64)
    H, W = cur.shape
    h, w = depth.shape
    z = sample_bilinear(depth.astype(np.float64), (p + 0.5) * [w / W, h / H] - 0.5)
    keep = okp & okn & np.isfinite(z) & (z > 0)
    if keep.sum() < MIN_POINTS:
        return None
    return p[keep], np.stack([qp[keep], qn[keep]]), z[keep]


def track_triplet(greys: tuple[np.ndarray, np.ndarray, np.ndarray], depth: np.ndarray, camera: Any,
                  max_points: int = 300, lens: np.ndarray | None = None) -> Tracks | None:
    """Corners of the middle frame tracked into both neighbours, with poses from PnP at `camera`; None if too few.

    greys: (prev, cur, next) (H, W) uint8 at the tracking resolution; depth (h, w) of cur at any size (z-depth;
    a fisheye's range); camera at the tracking resolution; lens (H, W) bool image circle (fisheye). Pinhole: only
    the corners that are PnP inliers in both neighbours are kept (moving objects and bad tracks fall out here)."""
    if camera.model_name != "pinhole":
        from selfcal_ros.core.bundle_fisheye import track_triplet_model

        return track_triplet_model(greys, depth, camera, max_points, lens)
    got = tracked_corners(greys, depth, max_points)
    if got is None:
        return None
    p, (qp, qn), z = got
    W = greys[1].shape[1]
    K = camera.K
    X = (np.linalg.solve(K, np.stack([p[:, 0], p[:, 1], np.ones(len(p))])) * z).T
    R, t, inl = np.empty((2, 3, 3)), np.empty((2, 3)), np.ones(len(p), bool)
    for s, q in enumerate((qp, qn)):
        got = pnp_inliers(X, q, K, threshold_px=max(1.0, W / 320))
        if got is None:
            return None
        rvec, t[s], mask = got
        R[s] = cv2.Rodrigues(rvec)[0]
        inl &= mask
    if inl.sum() < MIN_POINTS:
        return None
    log_z = np.log(z[inl])
    return Tracks(p[inl], np.stack([qp[inl], qn[inl]]), log_z, R, t, log_z.copy())


def _residuals(tr: Tracks, params: np.ndarray, R: np.ndarray, t: np.ndarray, log_depth: np.ndarray, jac: bool,
               need: tuple[int, ...] | None = None):
    """Pinhole: params (fx, fy, cx, cy) -> r (N, 4) reprojection residuals [prev u, v, next u, v], front (N, 4)
    bool, and with jac the Jacobians d/dlogz (N, 4), d/d(pose 12) (N, 4, 12), d/d(fx, fy, cx, cy) (N, 4, 4)
    (all four columns whatever `need` says: analytic and cheap)."""
    fx, fy, cx, cy = (float(v) for v in params[:4])
    n = len(tr)
    z = np.exp(log_depth)
    X = np.stack([(tr.p[:, 0] - cx) / fx * z, (tr.p[:, 1] - cy) / fy * z, z], 1)
    r, front = np.empty((n, 4)), np.empty((n, 4), bool)
    Ja, Jm, Jk = (np.zeros((n, 4)), np.zeros((n, 4, 12)), np.zeros((n, 4, 4))) if jac else (None, None, None)
    for s in range(2):
        RX = X @ R[s].T
        Y = RX + t[s]
        iz = 1.0 / np.where(np.abs(Y[:, 2]) < 1e-9, 1e-9, Y[:, 2])
        u, v = Y[:, 0] * iz, Y[:, 1] * iz
        rows = slice(2 * s, 2 * s + 2)
        r[:, rows] = np.stack([fx * u + cx - tr.q[s, :, 0], fy * v + cy - tr.q[s, :, 1]], 1)
        front[:, rows] = (Y[:, 2] > 1e-3)[:, None]
        if not jac:
            continue
        # d(pixel)/dY (N, 2, 3)
        P = np.zeros((n, 2, 3))
        P[:, 0, 0], P[:, 0, 2] = fx * iz, -fx * u * iz
        P[:, 1, 1], P[:, 1, 2] = fy * iz, -fy * v * iz
        pose_jacobians(P, RX, Ja[:, rows], Jm[:, rows, 6 * s:6 * s + 6])
        # K enters through the back-projected ray and through the projection.
        dX = np.zeros((n, 3, 4))
        dX[:, 0, 0] = -X[:, 0] / fx
        dX[:, 1, 1] = -X[:, 1] / fy
        dX[:, 0, 2] = -z / fx
        dX[:, 1, 3] = -z / fy
        Jk[:, rows] = np.einsum("nij,jk,nkl->nil", P, R[s], dX)
        Jk[:, 2 * s, 0] += u
        Jk[:, 2 * s + 1, 1] += v
        Jk[:, 2 * s, 2] += 1.0
        Jk[:, 2 * s + 1, 3] += 1.0
    return r, front, Ja, Jm, Jk


def pose_jacobians(P: np.ndarray, RX: np.ndarray, Ja: np.ndarray, Jm: np.ndarray) -> None:
    """Fill d(pixel)/dlog depth (N, 2) and d(pixel)/d(rotation update, translation) (N, 2, 6) of one source from
    P = d(pixel)/dY (N, 2, 3) and RX (N, 3), the rotated point (dY/dlog depth = R X, dY/d(delta) = -[R X]x)."""
    n = len(RX)
    Ja[:] = np.einsum("nij,nj->ni", P, RX)
    skew = np.zeros((n, 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = RX[:, 2], -RX[:, 1], RX[:, 0]
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = -RX[:, 2], RX[:, 1], -RX[:, 0]
    Jm[:, :, :3] = P @ skew
    Jm[:, :, 3:] = P


def _huber(r: np.ndarray, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """-> (cost, IRLS weight) elementwise."""
    a = np.abs(r)
    small = a < delta
    return np.where(small, 0.5 * r * r, delta * (a - 0.5 * delta)), np.where(small, 1.0, delta / np.maximum(a, 1e-12))


TRUNCATE = 10.0    # residuals beyond TRUNCATE * huber_px carry no weight (gross outliers, a rim corner)


def _robust(r: np.ndarray, ok: np.ndarray, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """Truncated Huber -> (cost, IRLS weight) elementwise; a point's four residuals are cut together."""
    c, w = _huber(r, delta)
    cut = TRUNCATE * delta
    out = (np.abs(r).max(1, keepdims=True) > cut) | ~ok
    cap = delta * (cut - 0.5 * delta)
    return np.where(out, cap, np.minimum(c, cap)), np.where(out, 0.0, w)


def _cost(res: ResidualFn, tracks: list[Tracks], params: np.ndarray, states: list[tuple], prior_sqrt: float,
          delta: float) -> float:
    total, count = 0.0, 0
    for tr, (R, t, lz) in zip(tracks, states):
        r, ok, *_ = res(tr, params, R, t, lz, jac=False)
        c, _ = _robust(r, ok, delta)
        total += float(c.sum()) + 0.5 * prior_sqrt ** 2 * float(((lz - tr.log_depth0) ** 2).sum())
        count += r.size
    return total / max(count, 1)


def _rodrigues(w: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(w, np.float64).reshape(3, 1))[0]


def bundle_adjust(tracks: list[Tracks], camera: Any, free: tuple[str, ...] = ("fx", "cx"), aspect_tie: bool = True,
                  iterations: int = 10, prior_weight: float = 0.01, huber_px: float = 1.0) -> BundleResult:
    """Levenberg-Marquardt on the camera's `free` parameters, the triplets' poses and corner depths.

    tracks: from track_triplet, updated in place (warm start for the next call); camera: PinholeCamera or
    FisheyeCamera start, at the tracking resolution; free: of fx, fy, cx, cy and a fisheye's shape names;
    aspect_tie: fx and fy scale together (one log-focal unknown, named "f"); prior_weight: weight of
    (log depth - log depth_prior)^2 per corner against a squared pixel (fixes each triplet's scale, and the depth
    of corners that parallax does not observe); huber_px: robust threshold (truncated at TRUNCATE x)."""
    res, names, domain = _model_of(camera)
    params = np.array([camera.as_dict()[n] for n in names], np.float64)
    tracks = [t for t in tracks if len(t) >= MIN_POINTS]
    cols = _columns(names, free, aspect_tie)
    nk = len(cols)
    prior_sqrt = float(np.sqrt(prior_weight))
    states = [(t.R.copy(), t.t.copy(), t.log_depth.copy()) for t in tracks]
    cost = _cost(res, tracks, params, states, prior_sqrt, huber_px)
    lam, done = 1e-3, 0
    for it in range(iterations if tracks else 0):
        S, g, cache = _normal_equations(res, tracks, params, states, cols, lam, prior_sqrt, huber_px)
        try:
            dk = -np.linalg.solve(S + 1e-12 * np.eye(nk), g) if nk else np.zeros(0)
        except np.linalg.LinAlgError:
            break
        new_params = _apply(params, dk, cols, names, domain)
        new_states = []
        for (R, t, lz), (AiB, Aig, h, b, c) in zip(states, cache):
            dm = -(Aig + AiB @ dk)
            dz = -(b + c @ np.concatenate([dm, dk])) / h
            R_new = np.stack([_rodrigues(dm[6 * s:6 * s + 3]) @ R[s] for s in range(2)])
            new_states.append((R_new, t + np.stack([dm[3:6], dm[9:12]]), lz + dz))
        new_cost = _cost(res, tracks, new_params, new_states, prior_sqrt, huber_px)
        if np.isfinite(new_cost) and new_cost < cost:
            params, states, cost, lam, done = new_params, new_states, new_cost, max(lam / 3, 1e-7), done + 1
        else:
            lam *= 5
            if lam > 1e4:
                break
    for tr, (R, t, lz) in zip(tracks, states):
        tr.R, tr.t, tr.log_depth = R, t, lz
    rot = np.array([[abs(v) for v in cv2.Rodrigues(tr.R[s])[0][:2, 0]] for tr in tracks for s in range(2)])
    std = _std(res, tracks, params, states, cols, names, prior_sqrt, huber_px) if tracks and nk else {}
    return BundleResult(_camera_like(camera, names, params), cost, done, int(sum(len(t) for t in tracks)),
                        np.degrees(rot.mean(0)) if len(rot) else np.zeros(2), std)


def _model_of(camera: Any) -> tuple[ResidualFn, tuple[str, ...], dict[str, tuple[float, float]]]:
    """-> (residual function, parameter names, open domain of the shape parameters) for the camera's model."""
    if camera.model_name == "pinhole":
        return _residuals, PARAM_NAMES, {}
    from selfcal_ros.core.bundle_fisheye import model_residuals

    m = camera.camera_model
    return model_residuals(m), tuple(m.param_names), dict(m.shape_domain)


def _camera_like(camera: Any, names: tuple[str, ...], params: np.ndarray) -> Any:
    values = dict(zip(names, params.tolist()))
    if camera.model_name == "pinhole":
        return PinholeCamera(camera.width, camera.height, **values)
    return type(camera).from_dict(camera.model, camera.width, camera.height, values, camera.fov_deg)


def _normal_equations(res: ResidualFn, tracks: list[Tracks], params: np.ndarray, states: list[tuple],
                      cols: list[tuple[int, ...]], lam: float, prior_sqrt: float, delta: float
                      ) -> tuple[np.ndarray, np.ndarray, list[tuple]]:
    """Damped normal equations reduced to the camera unknowns -> S (nk, nk), g (nk,), and per triplet what the
    back substitution needs: (A^-1 B, A^-1 g_pose, point h, point b, point-pose coupling c)."""
    nk = len(cols)
    need = tuple(sorted({i for g in cols for i in g}))
    S, g, cache = np.zeros((nk, nk)), np.zeros(nk), []
    for tr, (R, t, lz) in zip(tracks, states):
        r, ok, Ja, Jm, Jk_full = res(tr, params, R, t, lz, jac=True, need=need)
        _, w = _robust(r, ok, delta)
        G = np.concatenate([Jm, _k_jacobian(Jk_full, params, cols)], 2)       # (N, 4, 12 + nk)
        # Each corner's log depth (its 4 residuals and its prior) is eliminated first: scalar blocks h.
        h = ((w * Ja * Ja).sum(1) + prior_sqrt ** 2) * (1 + lam)
        b = (w * Ja * r).sum(1) + prior_sqrt ** 2 * (lz - tr.log_depth0)
        c = np.einsum("nij,ni->nj", G, w * Ja)                          # (N, 12 + nk)
        Hy = np.einsum("nij,ni,nik->jk", G, w, G)
        gy = np.einsum("nij,ni->j", G, w * r)
        diag = np.diag(Hy).copy()
        Hy = Hy - np.einsum("nj,nk->jk", c / h[:, None], c) + lam * np.diag(diag) + 1e-9 * np.eye(len(diag))
        gy = gy - (c * (b / h)[:, None]).sum(0)
        # Then the triplet's two poses (12 unknowns).
        A, B, C = Hy[:12, :12], Hy[:12, 12:], Hy[12:, 12:]
        AiB, Aig = np.linalg.solve(A, B), np.linalg.solve(A, gy[:12])
        S += C - B.T @ AiB
        g += gy[12:] - B.T @ Aig
        cache.append((AiB, Aig, h, b, c))
    return S, g, cache


def _std(res: ResidualFn, tracks: list[Tracks], params: np.ndarray, states: list[tuple], cols: list[tuple[int, ...]],
         names: tuple[str, ...], prior_sqrt: float, delta: float) -> dict[str, float]:
    """1-sigma of the camera unknowns at the solution: diag(S^-1) of the undamped reduced normal matrix times the
    residual variance (independent residuals assumed, so optimistic where tracking errors correlate)."""
    S, _, _ = _normal_equations(res, tracks, params, states, cols, 0.0, prior_sqrt, delta)
    n = sum(4 * len(t) for t in tracks)
    unknowns = sum(12 + len(t) for t in tracks) + len(cols)
    sigma2 = 2.0 * _cost(res, tracks, params, states, prior_sqrt, delta) * n / max(n - unknowns, 1)
    try:
        var = np.diag(np.linalg.inv(S)) * sigma2
    except np.linalg.LinAlgError:
        var = np.full(len(cols), np.inf)
    return {("f" if g == (0, 1) else names[g[0]]): float(np.sqrt(max(v, 0.0))) for g, v in zip(cols, var)}


def _columns(names: tuple[str, ...], free: tuple[str, ...], aspect_tie: bool) -> list[tuple[int, ...]]:
    """Unknowns as groups of parameter indices that move together: [(0, 1), (2,)] = tied focal, cx."""
    cols: list[tuple[int, ...]] = []
    if aspect_tie and ("fx" in free or "fy" in free):
        cols.append((0, 1))
    else:
        cols += [(i,) for i, n in enumerate(("fx", "fy")) if n in free]
    return cols + [(i,) for i, n in enumerate(names) if i >= 2 and n in free]


def _k_jacobian(Jk: np.ndarray, params: np.ndarray, cols: list[tuple[int, ...]]) -> np.ndarray:
    """(N, 4, P) d/d(parameters) -> (N, 4, nk): focal columns per log focal (d/dlog f = f d/df)."""
    if not cols:
        return np.zeros(Jk.shape[:2] + (0,))
    return np.stack([sum(Jk[..., i] * (params[i] if i < 2 else 1.0) for i in g) for g in cols], -1)


def _apply(params: np.ndarray, dk: np.ndarray, cols: list[tuple[int, ...]], names: tuple[str, ...],
           domain: dict[str, tuple[float, float]]) -> np.ndarray:
    """The update: focal lengths multiplicative (log), the rest additive; shape parameters kept inside their domain."""
    out = params.copy()
    for d, g in zip(dk, cols):
        for i in g:
            out[i] = out[i] * float(np.exp(d)) if i < 2 else out[i] + float(d)
            if names[i] in domain:
                lo, hi = domain[names[i]]
                out[i] = min(max(out[i], lo + 1e-6), hi - 1e-6)
    return out

"""Fitting one camera model to another over the valid field of view (Levenberg-Marquardt in pixels).

Uses: publishing a learned UCM / EUCM / DS camera as the `equidistant` (Kannala-Brandt) CameraInfo that OpenCV and
image_proc understand, and converting a nominal `equidistant` CameraInfo into the model being learned. Both are
least squares over the rays of a grid of valid pixels: minimise sum |pi_target(ray_i; p) - pix_i|^2.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from selfcal_ros.core.cameras.models import CameraModel
from selfcal_ros.core.cameras.fisheye_models import KannalaBrandtModel, ray_angle


def grid_pixels(width: int, height: int, step: float) -> torch.Tensor:
    """(2, N) float64 pixel centres on a grid of `step` px covering the image (edge pixels included)."""
    us = torch.arange(0.0, width - 1 + 1e-9, step, dtype=torch.float64)
    vs = torch.arange(0.0, height - 1 + 1e-9, step, dtype=torch.float64)
    us = torch.unique(torch.cat([us, us.new_tensor([width - 1.0])]))
    vs = torch.unique(torch.cat([vs, vs.new_tensor([height - 1.0])]))
    v, u = torch.meshgrid(vs, us, indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1)])


def valid_rays(model: CameraModel, params: torch.Tensor, width: int, height: int, step: float = 4.0,
               max_fov_deg: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Grid pixels inside the model's valid field of view and their unit rays.

    params (P,) -> pix (2, N), rays (3, N) float64. Valid: the pixel is in the model's image domain, its ray
    projects back (inside Omega) and lies within max_fov_deg / 2 of the optical axis (the lens' image circle)."""
    p = params.detach().to(torch.float64)[None]
    pix = grid_pixels(width, height, step)[None]
    rays = model.unproject(pix, p)
    rays = rays / rays.norm(dim=1, keepdim=True).clamp(min=1e-12)
    ok = model.unproject_valid(pix, p) & model.project(rays, p)[1]
    if max_fov_deg is not None:
        ok = ok & (ray_angle(rays) <= math.radians(max_fov_deg) / 2)
    keep = ok[0, 0]
    return pix[0][:, keep], rays[0][:, keep]


def fit_projection(model: CameraModel, init: torch.Tensor, rays: torch.Tensor, pix: torch.Tensor,
                   lower: torch.Tensor | None = None, upper: torch.Tensor | None = None,
                   iters: int = 60, tol: float = 1e-8, atol_px: float = 1e-6) -> tuple[torch.Tensor, float]:
    """Levenberg-Marquardt: params minimising |model.project(rays, params) - pix|.

    init (P,), rays (3, N), pix (2, N), optional box bounds (P,) -> (params (P,) float64, RMS residual px,
    sqrt(mean(du^2 + dv^2))). Stops when a step lowers the cost by less than `tol` (relative) or the RMS
    is below `atol_px`."""
    p = init.detach().to(torch.float64).clone()
    rays = rays.to(torch.float64)[None]
    target = pix.to(torch.float64)

    def residual(q: torch.Tensor) -> torch.Tensor:
        return (model.project(rays, q[None])[0][0] - target).reshape(-1)

    def jacobian(q: torch.Tensor) -> torch.Tensor:
        # Central differences, all 2P evaluations in one batched projection: in float64 they are accurate to
        # ~1e-9 relative, plenty for LM, and far cheaper here than torch.func's per-call overhead.
        h = 1e-6 * q.abs().clamp(min=1.0)
        Q = torch.cat([q + torch.diag(h), q - torch.diag(h)])               # (2P, P)
        proj = model.project(rays.expand(Q.shape[0], -1, -1), Q)[0]         # (2P, 2, N)
        d = (proj[:P] - proj[P:]).reshape(P, -1) / (2 * h[:, None])
        return d.T                                                           # (2N, P)

    def clamp(q: torch.Tensor) -> torch.Tensor:
        if lower is not None:
            q = torch.maximum(q, lower.to(q))
        if upper is not None:
            q = torch.minimum(q, upper.to(q))
        return q

    p = clamp(p)
    P = p.shape[0]
    r = residual(p)
    cost = float(r @ r)
    lam = 1e-3
    n = max(target.shape[1], 1)
    for _ in range(iters):
        if cost / n < atol_px ** 2:                          # exact fit already: stop
            break
        J = jacobian(p)
        A, g = J.T @ J, J.T @ r
        improved = False
        for _ in range(10):                                  # raise damping until a step lowers the cost
            step = torch.linalg.solve(A + lam * torch.diag(A.diagonal().clamp(min=1e-12)), -g)
            q = clamp(p + step)
            rq = residual(q)
            cq = float(rq @ rq)
            if math.isfinite(cq) and cq < cost:
                improved = cost - cq > tol * max(cost, 1e-30)
                p, r, cost, lam = q, rq, cq, max(lam / 3, 1e-9)
                break
            lam *= 10
        if not improved:
            break
    return p, math.sqrt(cost / n)


def fit_equidistant(model: CameraModel, params: torch.Tensor, width: int, height: int, step: float = 4.0,
                    max_fov_deg: float | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Kannala-Brandt K and D = (k1, k2, k3, k4) reproducing `model` over its valid field of view.

    params (P,) -> (K (3, 3) float64, D (4,) float64, RMS residual px over the grid's valid pixels)."""
    pix, rays = valid_rays(model, params, width, height, step, max_fov_deg)
    # Linear start, fx = fy = g0: u - cx = sum_j g_j theta^(2j+1) x / r (and v alike) is linear in (cx, cy, g).
    theta = ray_angle(rays[None])[0, 0]
    r = rays[:2].norm(dim=0).clamp(min=1e-12)
    powers = torch.stack([theta ** (2 * j + 1) for j in range(5)], 1)                # (N, 5)
    n = theta.shape[0]
    ones, zeros = torch.ones(n, 1, dtype=torch.float64), torch.zeros(n, 1, dtype=torch.float64)
    A = torch.cat([torch.cat([ones, zeros, powers * (rays[0] / r)[:, None]], 1),
                   torch.cat([zeros, ones, powers * (rays[1] / r)[:, None]], 1)])
    sol = torch.linalg.lstsq(A, torch.cat([pix[0], pix[1]])[:, None]).solution[:, 0]
    f = sol[2]
    init = torch.cat([torch.stack([f, f, sol[0], sol[1]]), sol[3:] / f])
    kb = KannalaBrandtModel()
    p, rms = fit_projection(kb, init, rays, pix)
    p = p.numpy()
    K = np.array([[p[0], 0.0, p[2]], [0.0, p[1], p[3]], [0.0, 0.0, 1.0]])
    return K, p[4:8].copy(), rms


def equidistant_params(K: np.ndarray, D: list[float] | np.ndarray) -> torch.Tensor:
    """(3, 3) K and D (k1..k4; missing ones are 0) -> (8,) KannalaBrandtModel params."""
    K = np.asarray(K, np.float64)
    d = [float(x) for x in D][:4]
    d += [0.0] * (4 - len(d))
    return torch.tensor([K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d], dtype=torch.float64)


# Shape-parameter starts that make each model's small-angle focal length equal fx (den ~ z near the axis).
_SHAPE_START = {"ucm": (0.5,), "eucm": (0.5, 1.0), "ds": (0.0, 0.5)}


def fit_from_equidistant(model: CameraModel, K: np.ndarray, D: list[float] | np.ndarray, width: int, height: int,
                         step: float = 4.0, max_fov_deg: float | None = None) -> tuple[torch.Tensor, float]:
    """Parameters of `model` (ucm | eucm | ds) fitted to an equidistant camera over its valid field of view.

    -> (params (P,) float64 in model.param_names order, RMS residual px)."""
    kb = KannalaBrandtModel()
    kbp = equidistant_params(K, D)
    pix, rays = valid_rays(kb, kbp, width, height, step, max_fov_deg)
    init = torch.cat([kbp[:4], torch.tensor(_SHAPE_START[model.name], dtype=torch.float64)])
    lower, upper = bounds_tensor(model, width, height)
    return fit_projection(model, init, rays, pix, lower, upper)


def bounds_tensor(model: CameraModel, width: int, height: int,
                  margin: float = 1e-4) -> tuple[torch.Tensor, torch.Tensor]:
    """(lower (P,), upper (P,)) float64 from the model's sigmoid bounds, pulled in by `margin` of the range."""
    b = model.param_bounds(width, height)
    lo = [b[n][1] + margin * b[n][0] for n in model.param_names]
    hi = [b[n][1] + (1 - margin) * b[n][0] for n in model.param_names]
    return torch.tensor(lo, dtype=torch.float64), torch.tensor(hi, dtype=torch.float64)


__all__ = ["grid_pixels", "valid_rays", "fit_projection", "fit_equidistant", "equidistant_params",
           "fit_from_equidistant", "bounds_tensor"]

"""K is identifiable from images when depth and motion are known, and exactly where DESIGN.md §1 says.

Ground truth from selfcal_ros.data.synthetic, rendered at 640x192 and area-downsampled to 320x96 (2x2 supersampling
makes the frames band-limited enough for bilinear warping; K follows with PinholeCamera.scaled). Depth and pose are
held at the truth through SelfCalModel.forward(depth=, pose=); only the IntrinsicNet parameters are optimised.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from selfcal_ros.core.cameras.models import PinholeModel
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.geometry import pinhole_params, warp
from selfcal_ros.core.losses import min_reprojection, photometric
from selfcal_ros.core.model import ModelConfig, SelfCalModel
from selfcal_ros.data.synthetic import generate

torch.set_num_threads(2)
W, H = 320, 96
CENTRES = list(range(1, 11))  # 10 triplets: aggregation over triplets is what makes K precise (DESIGN.md §1)
COARSE_EVALS, FINE_EVALS = 20, 16  # loss evaluations of L-BFGS at half and at full resolution
DTYPE = torch.float32  # the loss is precise to ~1e-7 relative, far below what 0.05 % in f changes


@dataclass
class Triplets:
    frames: torch.Tensor          # (B, 3, 3, H, W) float64 [prev, cur, next]
    depth: torch.Tensor           # (B, 1, H, W) true z-depth of cur
    pose: dict[int, torch.Tensor]  # {-1, +1}: (B, 4, 4) true T_src_tgt
    camera: PinholeCamera         # true K at (W, H)


_CACHE: dict[tuple, Triplets] = {}


def triplets(motion: str, pitch_roll: float = 0.3, seed: int = 0) -> Triplets:
    key = (motion, pitch_roll, seed)
    if key not in _CACHE:
        seq = generate(motion, frames=max(CENTRES) + 2, seed=seed, width=2 * W, height=2 * H, pitch_roll=pitch_roll)
        img = F.avg_pool2d(torch.from_numpy(seq.images).permute(0, 3, 1, 2).double() / 255, 2).to(DTYPE)
        # Inverse depth averages correctly across a 2x2 block of one surface seen at slightly different ranges.
        depth = (1 / F.avg_pool2d(1 / torch.from_numpy(seq.depth)[:, None].double(), 2)).to(DTYPE)
        frames = torch.stack([img[[c - 1 for c in CENTRES]], img[CENTRES], img[[c + 1 for c in CENTRES]]], 1)
        pose = {f: torch.from_numpy(np.stack([seq.relative_pose(c, c + f) for c in CENTRES])).to(DTYPE)
                for f in (-1, 1)}
        cam = PinholeCamera.from_K(seq.K, 2 * W, 2 * H).scaled(W, H)
        _CACHE[key] = Triplets(frames, depth[CENTRES], pose, cam)
    return _CACHE[key]


def model_for(start: PinholeCamera, width: int, height: int, aspect_tie: bool) -> SelfCalModel:
    cfg = ModelConfig(width=width, height=height, aspect_tie=aspect_tie, automask=False)
    return SelfCalModel(cfg, nominal=start).to(DTYPE)


def _lbfgs(model: SelfCalModel, data: Triplets, evals: int) -> PinholeCamera:
    opt = torch.optim.LBFGS(model.intrinsics.trainable_parameters(), lr=1, max_iter=evals, max_eval=evals,
                            line_search_fn="strong_wolfe", tolerance_grad=1e-12, tolerance_change=1e-15)

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = model(data.frames, depth=data.depth, pose=data.pose)[0]["photometric"]
        loss.backward()
        return loss

    opt.step(closure)
    return model.camera()


def half(data: Triplets) -> Triplets:
    """The same triplets at half resolution (area average; inverse depth averaged)."""
    b, n, c, h, w = data.frames.shape
    frames = F.avg_pool2d(data.frames.reshape(b * n, c, h, w), 2).reshape(b, n, c, h // 2, w // 2)
    depth = 1 / F.avg_pool2d(1 / data.depth, 2)
    return Triplets(frames, depth, data.pose, data.camera.scaled(w // 2, h // 2))


def fit_K(data: Triplets, start: PinholeCamera, aspect_tie: bool = False) -> PinholeCamera:
    """Minimise the photometric loss over the IntrinsicNet parameters alone: L-BFGS at half resolution from
    the start (cheap, gets within ~1 %), then at full resolution."""
    coarse = half(data)
    cam = _lbfgs(model_for(start, coarse.camera.width, coarse.camera.height, aspect_tie), coarse, COARSE_EVALS)
    # keep the nominal aspect for the tie: the fine model is initialised from the coarse estimate
    cam = cam.scaled(W, H)
    if aspect_tie:
        cam = PinholeCamera(W, H, cam.fx, cam.fx * start.fy / start.fx, cam.cx, cam.cy)
    return _lbfgs(model_for(cam, W, H, aspect_tie), data, FINE_EVALS)


def loss_at(data: Triplets, cam: PinholeCamera) -> float:
    """Photometric loss of the triplets under camera `cam` (true depth and pose)."""
    K = torch.from_numpy(cam.K).to(data.frames.dtype).expand(data.frames.shape[0], 3, 3)
    rep, valid = [], []
    for i, f in ((0, -1), (2, 1)):
        warped, ok = warp(data.frames[:, i], data.depth, data.pose[f], PinholeModel(), pinhole_params(K))
        rep.append(photometric(warped, data.frames[:, 1]))
        valid.append(ok)
    loss, _, weight = min_reprojection(rep, None, valid)
    return float((loss * weight).sum() / weight.sum())


def wrong_start(cam: PinholeCamera) -> PinholeCamera:
    """10 % wrong: focal lengths 10 % long, principal point off by 10 % of the image's half size."""
    return PinholeCamera(W, H, cam.fx * 1.1, cam.fy * 1.1, cam.cx + 0.1 * W / 2, cam.cy - 0.1 * H / 2)


def curvature(data: Triplets, name: str, rel: float = 0.1) -> float:
    """Relative loss rise when `name` of the true camera is scaled by 1 +- rel: ((L(-) + L(+)) / 2 - L(0)) / L(0).

    Evaluated at half resolution: (non-)observability is geometry, not resolution, and it is 4x cheaper."""
    data = half(data)
    cam = data.camera
    base = loss_at(data, cam)
    d = cam.as_dict()
    side = [loss_at(data, PinholeCamera(cam.width, cam.height, **{**d, name: d[name] * (1 + s * rel)}))
            for s in (-1, 1)]
    return (sum(side) / 2 - base) / base


def test_turns_recover_all_four():
    data = triplets("turns", pitch_roll=0.3)
    truth = data.camera
    got = fit_K(data, wrong_start(truth))
    assert abs(got.fx / truth.fx - 1) < 0.002, (got, truth)
    assert abs(got.fy / truth.fy - 1) < 0.005, (got, truth)
    assert abs(got.cx - truth.cx) < 0.5 and abs(got.cy - truth.cy) < 0.5, (got, truth)


def test_straight_is_flat_in_focal_lengths():
    # u' - cx = (u - cx) d / (d - tz): pure forward motion carries no focal length information.
    turns, straight = triplets("turns"), triplets("straight")
    ref = curvature(turns, "fx")
    for name in ("fx", "fy"):
        flat = curvature(straight, name)
        assert abs(flat) < 0.05 * ref, (name, flat, ref)
    # while the principal point (the focus of expansion) is still seen on straight roads
    assert curvature(straight, "cx") > 0.05 * ref


def test_yaw_only_is_flat_in_fy_and_the_aspect_tie_recovers_both():
    yaw = triplets("turns", pitch_roll=0.0)
    truth = yaw.camera
    c_fx, c_fy = curvature(yaw, "fx"), curvature(yaw, "fy")
    assert c_fx > 0 and abs(c_fy) < 0.1 * c_fx, (c_fx, c_fy)
    # Tied at the nominal aspect (the true one: pixel aspect does not drift), fy follows fx.
    start = wrong_start(truth)
    nominal = PinholeCamera(W, H, start.fx, start.fx * truth.fy / truth.fx, start.cx, start.cy)
    got = fit_K(yaw, nominal, aspect_tie=True)
    assert abs(got.fx / truth.fx - 1) < 0.002 and abs(got.fy / truth.fy - 1) < 0.002, (got, truth)
    assert abs(got.cx - truth.cx) < 0.5 and abs(got.cy - truth.cy) < 0.5, (got, truth)


def test_true_K_reproduces_the_target_and_wrong_K_does_not():
    # Warping the next frame with true depth, pose and K reproduces the target: the median photometric error on
    # visible pixels is a small fraction of the unwarped frame's; with K off by 5 % it is clearly larger.
    data = triplets("turns")
    cam = data.camera

    def median_error(c: PinholeCamera) -> float:
        K = torch.from_numpy(c.K).to(DTYPE).expand(data.frames.shape[0], 3, 3)
        warped, valid = warp(data.frames[:, 2], data.depth, data.pose[1], PinholeModel(), pinhole_params(K))
        return float(photometric(warped, data.frames[:, 1])[valid].median())

    true = median_error(cam)
    unwarped = float(photometric(data.frames[:, 2], data.frames[:, 1]).median())
    assert true < 0.1 * unwarped and true < 0.02, (true, unwarped)
    for s in (0.95, 1.05):
        assert median_error(PinholeCamera(W, H, cam.fx * s, cam.fy * s, cam.cx, cam.cy)) > 1.08 * true
    # and the aggregate loss the calibrator minimises agrees
    base = loss_at(data, cam)
    assert loss_at(data, PinholeCamera(W, H, cam.fx * 1.05, cam.fy * 1.05, cam.cx, cam.cy)) > base * 1.01


def test_loss_gradient_matches_finite_differences():
    # float64 through SelfCalModel -> IntrinsicNet -> K -> warp -> loss: autograd's d loss / d (fx, fy, cx, cy)
    # (chain rule through the sigmoid) against central differences of the loss in pixels.
    data = triplets("turns")
    x0, y0, w, h = 80, 24, 128, 48
    frames = data.frames[:2, :, :, y0:y0 + h, x0:x0 + w].double().contiguous()
    depth = data.depth[:2, :, y0:y0 + h, x0:x0 + w].double().contiguous()
    pose = {f: p[:2].double() for f, p in data.pose.items()}
    cam = data.camera.cropped(x0, y0, w, h)
    start = PinholeCamera(w, h, cam.fx * 1.02, cam.fy * 0.99, cam.cx + 0.7, cam.cy - 0.4)
    model = SelfCalModel(ModelConfig(width=w, height=h, aspect_tie=False, automask=False), nominal=start).double()
    loss = model(frames, depth=depth, pose=pose)[0]["photometric"]
    loss.backward()
    net = model.intrinsics
    for i, name in enumerate(net.names):
        sig = torch.sigmoid(net.raw[name].detach())
        grad = float(net.raw[name].grad / (net.scale[i] * sig * (1 - sig)))  # d loss / d value
        step = 1e-5  # bilinear sampling is piecewise linear: a small step crosses few of its kinks
        vals = []
        for s in (1, -1):
            net.set_camera(PinholeCamera(w, h, **{**start.as_dict(), name: start.as_dict()[name] + s * step}))
            with torch.no_grad():
                vals.append(float(model(frames, depth=depth, pose=pose)[0]["photometric"]))
        net.set_camera(start)
        fd = (vals[0] - vals[1]) / (2 * step)
        assert abs(grad) > 1e-7, name
        assert grad == pytest.approx(fd, rel=1e-3, abs=1e-9), (name, grad, fd)

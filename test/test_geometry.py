"""Geometry: rotations, poses, backprojection/projection, grid_sample pixel convention, view synthesis."""
from __future__ import annotations

import math

import pytest
import torch

from selfcal_ros.core.cameras.models import CameraModel, PinholeModel
from selfcal_ros.core.geometry import (axis_angle_to_matrix, backproject, intrinsics_inverse, matrix_to_axis_angle,
                                       pinhole_params, pose_from_axisangle_translation, project, skew, transform,
                                       warp)

torch.set_num_threads(2)
D = torch.float64


def _K(b: int = 1, fx: float = 90.0, fy: float = 95.0, cx: float = 31.5, cy: float = 15.5) -> torch.Tensor:
    return torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=D).expand(b, 3, 3).clone()


def test_axis_angle_matches_matrix_exponential():
    g = torch.Generator().manual_seed(0)
    aa = torch.randn(16, 3, generator=g, dtype=D)
    aa = torch.cat([aa, aa[:4] * 1e-9, torch.zeros(1, 3, dtype=D)])
    R = axis_angle_to_matrix(aa)
    assert torch.allclose(R, torch.linalg.matrix_exp(skew(aa)), atol=1e-12)
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=D).expand_as(R), atol=1e-12)


def test_matrix_to_axis_angle_inverts():
    g = torch.Generator().manual_seed(1)
    axis = torch.nn.functional.normalize(torch.randn(12, 3, generator=g, dtype=D), dim=1)
    angles = torch.tensor([1e-7, 1e-3, 0.1, 0.5, 1.0, 2.0, 3.0, 3.1, 3.13, 3.1405, 3.1414, 0.0], dtype=D)
    aa = axis * angles[:, None]
    back = matrix_to_axis_angle(axis_angle_to_matrix(aa))
    assert torch.allclose(back, aa, atol=1e-7)


def test_axis_angle_gradient_finite_at_zero():
    aa = torch.zeros(1, 3, dtype=D, requires_grad=True)
    (axis_angle_to_matrix(aa) * torch.arange(9.0, dtype=D).view(1, 3, 3)).sum().backward()
    assert torch.isfinite(aa.grad).all()
    # d R / d aa at 0 is the generator: R ~ I + [aa]x
    assert torch.allclose(torch.autograd.functional.jacobian(lambda a: axis_angle_to_matrix(a)[0, 2, 1], aa),
                          torch.tensor([[1.0, 0, 0]], dtype=D))


def test_pose_invert():
    aa = torch.tensor([[0.1, -0.2, 0.05]], dtype=D)
    t = torch.tensor([[0.3, 0.1, -1.0]], dtype=D)
    T = pose_from_axisangle_translation(aa, t)
    Ti = pose_from_axisangle_translation(aa, t, invert=True)
    assert torch.allclose(T @ Ti, torch.eye(4, dtype=D)[None], atol=1e-12)
    assert torch.allclose(T[0, :3, 3], t[0]) and T[0, 3].tolist() == [0, 0, 0, 1]


def test_backproject_project_round_trip():
    K = _K(2)
    depth = torch.rand(2, 1, 8, 12, dtype=D) * 10 + 1
    X = backproject(depth, intrinsics_inverse(K))
    assert torch.allclose(X[:, 2], depth.reshape(2, -1))
    pix, valid = project(X, K, (8, 12))
    v, u = torch.meshgrid(torch.arange(8.0, dtype=D), torch.arange(12.0, dtype=D), indexing="ij")
    assert torch.allclose(pix[:, 0], u.reshape(-1).expand(2, -1)) and torch.allclose(pix[:, 1], v.reshape(-1))
    assert valid.all()
    assert torch.allclose(intrinsics_inverse(K), torch.linalg.inv(K))


def test_project_validity():
    K = _K()
    X = torch.tensor([[[0.0, 0.0, 10.0, 0.0], [0.0, 0.0, 0.0, 0.0], [1.0, -1.0, 1.0, 1e-4]]], dtype=D)
    pix, valid = project(X, K, (32, 64))
    # in front & centred; behind; far outside to the right; too close to the image plane
    assert valid[0, 0].tolist() == [True, False, False, False]
    assert pix[0, :, 0].tolist() == [31.5, 15.5]


def test_transform():
    T = torch.eye(4, dtype=D)[None].clone()
    T[0, :3, :3] = axis_angle_to_matrix(torch.tensor([[0, 0, math.pi / 2]], dtype=D))
    T[0, :3, 3] = torch.tensor([1.0, 2.0, 3.0])
    X = torch.tensor([[[1.0], [0.0], [0.0]]], dtype=D)
    assert torch.allclose(transform(T, X)[0, :, 0], torch.tensor([1.0, 3.0, 3.0], dtype=D))


def test_warp_identity_is_exact():
    # With T = I every pixel samples its own centre: exact only with the correct align_corners=False mapping.
    src = torch.rand(2, 3, 16, 40, dtype=D)
    depth = torch.rand(2, 1, 16, 40, dtype=D) + 2
    warped, valid = warp(src, depth, torch.eye(4, dtype=D).expand(2, 4, 4), PinholeModel(),
                         pinhole_params(_K(2, cx=19.5, cy=7.5)))
    assert torch.allclose(warped, src, atol=1e-12) and valid.all()


def test_warp_integer_shift_is_exact():
    # A sideways translation tx at constant depth z moves every pixel by fx * tx / z: here exactly 3 pixels.
    src = torch.rand(1, 3, 16, 40, dtype=D)
    depth = torch.full((1, 1, 16, 40), 5.0, dtype=D)
    T = torch.eye(4, dtype=D)[None].clone()
    T[0, 0, 3] = 3 * 5.0 / 90.0
    warped, valid = warp(src, depth, T, PinholeModel(), pinhole_params(_K()))
    assert torch.allclose(warped[..., :-3], src[..., 3:], atol=1e-12)
    assert valid[..., :-3].all() and not valid[..., -3:].any()
    # border padding repeats the last column for pixels that leave the image
    assert torch.allclose(warped[..., -1], src[..., -1], atol=1e-12)


def test_warp_half_pixel_shift_interpolates():
    src = torch.rand(1, 1, 4, 20, dtype=D)
    depth = torch.full((1, 1, 4, 20), 2.0, dtype=D)
    T = torch.eye(4, dtype=D)[None].clone()
    T[0, 0, 3] = 0.5 * 2.0 / 90.0
    warped, _ = warp(src, depth, T, PinholeModel(), pinhole_params(_K()))
    assert torch.allclose(warped[..., :-1], (src[..., :-1] + src[..., 1:]) / 2, atol=1e-12)


def test_the_pinhole_fold_matches_the_generic_chain():
    """PinholeModel.transfer folds K R K^-1 into one product; CameraModel.transfer unprojects, moves and projects:
    the same source pixels and validity."""
    g = torch.Generator().manual_seed(2)
    depth = torch.rand(2, 1, 24 * 48, generator=g, dtype=D) * 5 + 3
    T = pose_from_axisangle_translation(torch.randn(2, 3, generator=g, dtype=D) * 0.02,
                                        torch.randn(2, 3, generator=g, dtype=D) * 0.2)
    params, m = pinhole_params(_K(2)), PinholeModel()
    pix = torch.stack(torch.meshgrid(torch.arange(48, dtype=D), torch.arange(24, dtype=D), indexing="xy")).reshape(2, -1)
    a, va = m.transfer(pix, depth, T, params)
    b, vb = CameraModel.transfer(m, pix, depth, T, params)
    assert torch.allclose(a, b, atol=1e-10) and torch.equal(va, vb)


def test_warp_matches_kornia_inside_image():
    # kornia's warp_frame_depth is an independent implementation (align_corners=True with u / (W - 1) scaling):
    # on pixels that stay inside the image both must agree.
    kdepth = pytest.importorskip("kornia.geometry.depth")
    g = torch.Generator().manual_seed(3)
    src = torch.rand(2, 3, 24, 48, generator=g)
    depth = torch.rand(2, 1, 24, 48, generator=g) * 5 + 3
    T = pose_from_axisangle_translation(torch.randn(2, 3, generator=g) * 0.02, torch.randn(2, 3, generator=g) * 0.2)
    K = _K(2).float()
    ours, valid = warp(src, depth, T, PinholeModel(), pinhole_params(K))
    theirs = kdepth.warp_frame_depth(src, depth, T, K)
    # kornia pads with zeros: compare where all four bilinear taps lie inside the image.
    b, _, h, w = src.shape
    X = transform(T, backproject(depth, intrinsics_inverse(K)))
    pix, _ = project(X, K)
    u, v = pix[:, 0].reshape(b, 1, h, w), pix[:, 1].reshape(b, 1, h, w)
    inner = (valid & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)).expand_as(ours)
    assert inner.float().mean() > 0.5
    assert torch.allclose(ours[inner], theirs[inner], atol=1e-4)


def test_warp_gradients_reach_depth_pose_and_K():
    g = torch.Generator().manual_seed(4)
    src = torch.rand(1, 3, 16, 32, generator=g, dtype=D)
    depth = (torch.rand(1, 1, 16, 32, generator=g, dtype=D) * 3 + 4).requires_grad_()
    aa = torch.tensor([[0.01, 0.02, 0.0]], dtype=D, requires_grad=True)
    t = torch.tensor([[0.05, 0.0, 0.3]], dtype=D, requires_grad=True)
    K = _K().requires_grad_()
    warped, _ = warp(src, depth, pose_from_axisangle_translation(aa, t), PinholeModel(), pinhole_params(K))
    (warped * torch.rand(warped.shape, generator=g, dtype=D)).sum().backward()
    for x in (depth, aa, t):
        assert x.grad is not None and x.grad.abs().sum() > 0
    assert (K.grad[0, [0, 1, 0, 1], [0, 1, 2, 2]].abs() > 0).all()

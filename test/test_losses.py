"""SSIM, photometric error, min-reprojection with auto-masking, smoothness."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from selfcal_ros.core.losses import INVALID_LOSS, min_reprojection, photometric, smoothness, smoothness_weight, ssim

torch.set_num_threads(2)
D = torch.float64


def _ssim_reference(x: torch.Tensor, y: torch.Tensor, i: int, j: int) -> torch.Tensor:
    """SSIM at one pixel from its 3x3 reflection-padded window, written out by hand."""
    xp = F.pad(x, (1, 1, 1, 1), mode="reflect")[0, :, i:i + 3, j:j + 3].reshape(x.shape[1], 9)
    yp = F.pad(y, (1, 1, 1, 1), mode="reflect")[0, :, i:i + 3, j:j + 3].reshape(x.shape[1], 9)
    mx, my = xp.mean(1), yp.mean(1)
    vx = (xp * xp).mean(1) - mx * mx
    vy = (yp * yp).mean(1) - my * my
    cxy = (xp * yp).mean(1) - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    return (2 * mx * my + c1) * (2 * cxy + c2) / ((mx ** 2 + my ** 2 + c1) * (vx + vy + c2))


def test_ssim_matches_hand_computation():
    g = torch.Generator().manual_seed(0)
    x, y = torch.rand(1, 3, 7, 9, generator=g, dtype=D), torch.rand(1, 3, 7, 9, generator=g, dtype=D)
    s = ssim(x, y)
    assert s.shape == (1, 3, 7, 9)
    for i, j in [(0, 0), (3, 4), (6, 8), (0, 5), (6, 0)]:  # corners and borders exercise the reflection padding
        assert torch.allclose(s[0, :, i, j], _ssim_reference(x, y, i, j))


def test_ssim_identity_and_symmetry():
    x = torch.rand(2, 3, 10, 12, dtype=D)
    y = torch.rand(2, 3, 10, 12, dtype=D)
    assert torch.allclose(ssim(x, x), torch.ones_like(x))
    assert torch.allclose(ssim(x, y), ssim(y, x))
    assert (ssim(x, y) < 0.9).float().mean() > 0.9


def test_photometric_weights():
    x = torch.rand(1, 3, 10, 12, dtype=D)
    assert photometric(x, x).abs().max() < 1e-12
    # Pure L1 part: add a constant and compare to the formula with the SSIM part computed directly.
    y = x + 0.1
    expect = 0.85 * ((1 - ssim(y, x)) / 2).clamp(0, 1).mean(1, keepdim=True) + 0.15 * 0.1
    assert photometric(y, x).shape == (1, 1, 10, 12)
    assert torch.allclose(photometric(y, x), expect)


def test_min_reprojection_and_automask():
    a = torch.tensor([[[[0.1, 0.5, 0.9]]]], dtype=D)
    b = torch.tensor([[[[0.3, 0.2, 0.8]]]], dtype=D)
    ident = torch.tensor([[[[0.5, 0.5, 0.05]]]], dtype=D)
    loss, mask, weight = min_reprojection([a, b], None)
    assert loss.flatten().tolist() == [0.1, 0.2, 0.8] and mask.all() and (weight == 1).all()
    loss, mask, _ = min_reprojection([a, b], [ident, ident], noise=0.0)
    assert loss.flatten().tolist() == [0.1, 0.2, 0.05]
    assert mask.flatten().tolist() == [True, True, False]  # the static pixel is masked out of the gradient
    # invalid pixels do not vote; a pixel no source sees drops out
    va = torch.tensor([[[[False, True, False]]]])
    vb = torch.tensor([[[[True, False, False]]]])
    loss, mask, weight = min_reprojection([a, b], None, [va, vb])
    assert loss.flatten().tolist()[:2] == [0.3, 0.5] and weight.flatten().tolist() == [1, 1, 0]
    assert loss.flatten()[2] == INVALID_LOSS


def test_automask_noise_breaks_ties():
    a = torch.full((1, 1, 20, 20), 0.3)
    _, mask, _ = min_reprojection([a], [a.clone()], noise=1e-5)
    assert 0.2 < mask.float().mean() < 0.8  # ties go either way at random, not always to one side


def test_smoothness_edge_aware_and_scale_invariant():
    flat_img = torch.zeros(1, 3, 8, 8, dtype=D)
    disp = torch.rand(1, 1, 8, 8, dtype=D) + 0.1
    assert smoothness(torch.full((1, 1, 8, 8), 0.4, dtype=D), flat_img) == 0
    s = smoothness(disp, flat_img)
    assert s > 0
    assert torch.allclose(smoothness(disp * 7, flat_img), s)  # mean-normalised disparity
    edges = torch.rand(1, 3, 8, 8, dtype=D)
    assert smoothness(disp, edges) < s  # image gradients discount disparity gradients
    assert smoothness_weight(0) == 1e-3 and smoothness_weight(3) == pytest.approx(1e-3 / 8)


def test_photometric_gradient_finite_differences():
    g = torch.Generator().manual_seed(5)
    x = torch.rand(1, 3, 4, 5, generator=g, dtype=D, requires_grad=True)
    y = torch.rand(1, 3, 4, 5, generator=g, dtype=D)
    assert torch.autograd.gradcheck(lambda a: photometric(a, y), (x,), fast_mode=True)

"""The layout penalty against a pair-by-pair loop, its gradient, and the codes that define it."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from defeat.losses.layout import layout_covariance, layout_penalty
from eval.feature_diagnostics import positional_share


def _pairs_brute(f: torch.Tensor) -> float:
    """Every pixel, every ordered pair of different images, the inner product of the centred descriptors."""
    B, n, H, W = f.shape
    mu = [sum(float(f[b, c, y, x]) for b in range(B) for y in range(H) for x in range(W)) / (B * H * W)
          for c in range(n)]
    acc, count = 0.0, 0
    for y in range(H):
        for x in range(W):
            for b in range(B):
                for b2 in range(B):
                    if b != b2:
                        acc += sum((float(f[b, c, y, x]) - mu[c]) * (float(f[b2, c, y, x]) - mu[c]) for c in range(n))
                        count += 1
    return acc / count


def test_layout_covariance_matches_a_pair_loop():
    g = torch.Generator().manual_seed(0)
    shared = torch.randn(1, 3, 4, 5, generator=g, dtype=torch.float64)
    f = F.normalize(shared + 0.7 * torch.randn(3, 3, 4, 5, generator=g, dtype=torch.float64), dim=1)
    got = layout_covariance(f)
    assert got.item() == pytest.approx(_pairs_brute(f), rel=1e-10, abs=1e-14)
    assert got.item() > 0.05   # the shared map makes images agree at the same pixel


def test_a_code_of_position_is_penalised_and_images_that_share_nothing_are_not():
    v, u = torch.meshgrid(torch.arange(12.0), torch.arange(16.0), indexing="ij")
    code = F.normalize(torch.stack([torch.sin(u / 4), torch.cos(u / 4), torch.sin(v / 3)]), dim=0)
    same = code[None].expand(4, -1, -1, -1)
    variance = ((same - same.mean(dim=(0, 2, 3), keepdim=True)) ** 2).sum(dim=1).mean()
    assert layout_penalty(same).item() == pytest.approx(variance.item(), rel=1e-5)   # all of it is layout
    noise = F.normalize(torch.randn(4, 3, 12, 16, generator=torch.Generator().manual_seed(1)), dim=1)
    assert abs(layout_covariance(noise).item()) < 0.05
    opposite = torch.cat([same[:1], -same[:1]])     # two images that disagree everywhere
    assert layout_covariance(opposite).item() < 0 and layout_penalty(opposite).item() == 0.0
    with pytest.raises(ValueError, match="B >= 2"):
        layout_covariance(same[:1])


def test_layout_penalty_gradient():
    g = torch.Generator().manual_seed(2)
    f = (torch.randn(1, 2, 3, 4, generator=g, dtype=torch.float64)
         + 0.5 * torch.randn(3, 2, 3, 4, generator=g, dtype=torch.float64)).requires_grad_()
    assert layout_covariance(f).item() > 0      # away from the clamp's kink
    assert torch.autograd.gradcheck(layout_penalty, (f,))


def test_over_the_variance_it_is_an_affine_function_of_the_positional_share():
    """cov / V = (B s - 1) / (B - 1) with s the diagnostics' positional share of the same maps (written apart)."""
    g = torch.Generator().manual_seed(3)
    f = F.normalize(torch.randn(1, 4, 6, 7, generator=g, dtype=torch.float64)
                    + 0.8 * torch.randn(5, 4, 6, 7, generator=g, dtype=torch.float64), dim=1)
    B = f.shape[0]
    var = ((f - f.mean(dim=(0, 2, 3), keepdim=True)) ** 2).sum(dim=1).mean()
    s = positional_share(f.numpy())
    assert (layout_covariance(f) / var).item() == pytest.approx((B * s - 1) / (B - 1), rel=1e-10)

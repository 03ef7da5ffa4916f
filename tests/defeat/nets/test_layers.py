"""Small layers of the networks against references written differently."""
from __future__ import annotations

import math

import pytest
import torch

from defeat.nets.layers import unit_channels


def _loop_reference(x: torch.Tensor, eps: float) -> torch.Tensor:
    """Per pixel, in float64 Python arithmetic: v / max(|v|, eps)."""
    out = torch.empty_like(x, dtype=torch.float64)
    B, C, H, W = x.shape
    for b in range(B):
        for i in range(H):
            for j in range(W):
                v = [float(x[b, c, i, j]) for c in range(C)]
                n = max(math.sqrt(sum(t * t for t in v)), eps)
                for c in range(C):
                    out[b, c, i, j] = v[c] / n
    return out


@pytest.mark.parametrize("layout", [torch.contiguous_format, torch.channels_last])
def test_unit_channels_matches_a_per_pixel_loop_in_both_layouts(layout: torch.memory_format) -> None:
    x = torch.randn(2, 5, 4, 6, generator=torch.Generator().manual_seed(0))
    x[0, :, 1, 2] = 0.0                       # a zero vector stays zero (divided by eps, not by 0)
    x[1, :, 3, 5] = 1e-14                     # below eps: divided by eps, as F.normalize does
    y = unit_channels(x.contiguous(memory_format=layout))
    ref = _loop_reference(x, 1e-12)
    assert torch.allclose(y.double(), ref, rtol=1e-6, atol=1e-7)
    norms = y.double().norm(dim=1)
    assert torch.allclose(norms[norms > 0.5], torch.ones(()).double(), atol=1e-6)
    assert torch.all(y[0, :, 1, 2] == 0)


@pytest.mark.parametrize("layout", [torch.contiguous_format, torch.channels_last])
def test_unit_channels_gradcheck(layout: torch.memory_format) -> None:
    x = torch.randn(1, 4, 3, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    x = x.contiguous(memory_format=layout).requires_grad_(True)
    assert torch.autograd.gradcheck(unit_channels, (x,), eps=1e-6, atol=1e-6)

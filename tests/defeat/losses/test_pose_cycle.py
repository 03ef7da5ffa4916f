"""The pose cycle term against a float64 computation through the rotation angle, its gradient, and the shortcut
it is there to catch (the same transform both ways)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from defeat.geometry import axis_angle_to_matrix, invert_transform
from defeat.losses.pose_cycle import pose_cycle


def _transforms(n: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    T = torch.eye(4, dtype=dtype).repeat(n, 1, 1)
    T[:, :3, :3] = axis_angle_to_matrix(0.2 * torch.randn(n, 3, generator=g, dtype=dtype))
    T[:, :3, 3] = 0.05 * torch.randn(n, 3, generator=g, dtype=dtype)
    return T


def _brute(T_ba: np.ndarray, T_ab: np.ndarray, ru: float, tu: float) -> float:
    """Pair by pair: ||R - I||_F^2 = 4 (1 - cos theta), theta from the trace of the composed rotation."""
    total = 0.0
    for a, b in zip(T_ba, T_ab):
        E = b @ a
        cos = (np.trace(E[:3, :3]) - 1.0) / 2.0
        total += 2.0 * (1.0 - cos) / ru ** 2 + float(E[:3, 3] @ E[:3, 3]) / tu ** 2
    return total / len(T_ba)


def test_matches_the_rotation_angle_computation():
    T_ba, T_ab = _transforms(6, 0), _transforms(6, 1)
    got = pose_cycle(T_ba, T_ab, 0.01, 0.02)
    assert got.item() == pytest.approx(_brute(T_ba.numpy(), T_ab.numpy(), 0.01, 0.02), rel=1e-10)


def test_zero_for_inverse_transforms():
    T = _transforms(5, 2)
    assert pose_cycle(T, invert_transform(T), 0.01, 0.01).item() == pytest.approx(0.0, abs=1e-20)


def test_the_same_transform_both_ways_counts_twice_the_motion():
    """A pose read off the scene: (a, b) and (b, a) get the same T; the composition rotates by 2 theta."""
    theta, t = 0.05, torch.tensor([0.0, 0.0, -0.01], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)[None].clone()
    T[0, :3, :3] = axis_angle_to_matrix(torch.tensor([[0.0, theta, 0.0]], dtype=torch.float64))
    T[0, :3, 3] = t
    E_t = T[0, :3, :3] @ t + t
    want = 2 * (1 - math.cos(2 * theta)) / 0.01 ** 2 + float(E_t @ E_t) / 0.01 ** 2
    assert pose_cycle(T, T, 0.01, 0.01).item() == pytest.approx(want, rel=1e-12)


def test_gradcheck():
    aa = (0.2 * torch.randn(3, 6, generator=torch.Generator().manual_seed(3), dtype=torch.float64)).requires_grad_()

    def f(v):
        T = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
        T = T.clone()
        T[:, :3, :3] = axis_angle_to_matrix(v[:, :3])
        T[:, :3, 3] = v[:, 3:]
        return pose_cycle(T, T.flip(0), 0.1, 0.1)

    assert torch.autograd.gradcheck(f, (aa,))


def test_shapes_are_checked():
    with pytest.raises(ValueError, match="must both be"):
        pose_cycle(torch.eye(4)[None], torch.eye(4)[None].repeat(2, 1, 1), 0.01, 0.01)

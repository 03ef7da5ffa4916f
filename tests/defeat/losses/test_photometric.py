"""Psi (eq. 11) on images and feature maps."""
from __future__ import annotations

import numpy as np
import torch

from defeat.losses.photometric import psi
from defeat.losses.ssim import ssim


def test_psi_formula_images_and_features():
    g = torch.Generator().manual_seed(0)
    for C in (3, 16):
        a = torch.rand(2, C, 6, 8, generator=g, dtype=torch.float64)
        b = torch.rand(2, C, 6, 8, generator=g, dtype=torch.float64)
        out = psi(a, b, alpha=0.85)
        assert out.shape == (2, 1, 6, 8)
        s = ssim(a, b).numpy()
        expected = (0.85 * np.clip((1 - s) / 2, 0, 1) + 0.15 * np.abs(a.numpy() - b.numpy())).mean(axis=1, keepdims=True)
        np.testing.assert_allclose(out.numpy(), expected, atol=1e-12)


def test_psi_zero_for_identical_and_pure_l1_at_alpha_zero():
    g = torch.Generator().manual_seed(1)
    a = torch.rand(1, 3, 5, 5, generator=g, dtype=torch.float64)
    np.testing.assert_allclose(psi(a, a).numpy(), 0.0, atol=1e-12)
    b = a + 0.1
    np.testing.assert_allclose(psi(a, b, alpha=0.0).numpy(), 0.1, atol=1e-12)
    # a brightness offset leaves SSIM's structure term but not its luminance term: psi grows with it
    assert psi(a, a + 0.2).mean() > psi(a, a + 0.1).mean()


def test_psi_gradcheck():
    g = torch.Generator().manual_seed(2)
    a = torch.rand(1, 2, 4, 4, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.rand(1, 2, 4, 4, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(psi, (a, b))


def test_compiled_warp_error_matches_eager():
    from defeat.losses.photometric import psi, warp_error

    g = torch.Generator().manual_seed(3)
    a, b = torch.rand(2, 3, 16, 24, generator=g), torch.rand(2, 3, 16, 24, generator=g)
    assert torch.allclose(warp_error(a, b, 0.85, compiled=True), psi(a, b, 0.85), atol=1e-6)
    assert torch.equal(warp_error(a, b, 0.85, compiled=False), psi(a, b, 0.85))


def test_warp_error_falls_back_to_eager_when_compilation_fails(monkeypatch):
    import pytest

    from defeat.losses import photometric
    from defeat.losses.compiled import CompiledOrEager

    def broken(self):
        raise RuntimeError("no compiler here")

    monkeypatch.setattr(photometric, "_PSI", CompiledOrEager(photometric.psi, "the warp error"))
    monkeypatch.setattr(CompiledOrEager, "compile", broken)
    a, b = torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 8)
    with pytest.warns(RuntimeWarning, match="no compiler here"):
        out = photometric.warp_error(a, b, 0.85, compiled=True)
    assert torch.equal(out, photometric.psi(a, b, 0.85))
    assert photometric._PSI.eager_only   # later calls go straight to eager

"""The warp error Psi of eq. 11, shared by the photometric (eq. 12) and feature (eq. 13) losses."""
from __future__ import annotations

import torch

from .compiled import CompiledOrEager
from .ssim import ssim


def psi(a: torch.Tensor, b: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    """Per-pixel ``alpha * (1 - SSIM)/2 + (1 - alpha) * |a - b|``, averaged over channels.

    The SSIM term is clamped to [0, 1] as in monodepth2 (it can leave that range by round-off).
    Works on RGB images and on n-channel feature maps alike.

    Args:
        a, b: (B, C, H, W).
    Returns:
        (B, 1, H, W) error map.
    """
    dssim = ((1.0 - ssim(a, b)) / 2.0).clamp(0.0, 1.0).mean(dim=1, keepdim=True)
    l1 = (a - b).abs().mean(dim=1, keepdim=True)
    return alpha * dssim + (1.0 - alpha) * l1


_PSI = CompiledOrEager(psi, "the warp error")


def warp_error(a: torch.Tensor, b: torch.Tensor, alpha: float = 0.85, compiled: bool = False) -> torch.Tensor:
    """:func:`psi`, optionally through ``torch.compile`` (:class:`~.compiled.CompiledOrEager`): Psi is a chain
    of a dozen elementwise operations around five window means."""
    return _PSI(a, b, alpha, compiled=compiled)

"""The warp error Psi of eq. 11, shared by the photometric (eq. 12) and feature (eq. 13) losses."""
from __future__ import annotations

import functools
import warnings

import torch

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


_eager_only = False


@functools.lru_cache(maxsize=1)
def _compiled_psi():
    return torch.compile(psi, dynamic=False)


def warp_error(a: torch.Tensor, b: torch.Tensor, alpha: float = 0.85, compiled: bool = False) -> torch.Tensor:
    """:func:`psi`, optionally through ``torch.compile``.

    Psi is a chain of a dozen elementwise operations around five window means, memory-bound in eager
    mode; compiled, they fuse into a few kernels. The first call of each input shape compiles (seconds);
    where compilation is unavailable (no C++ compiler, an unsupported backend) a warning is printed once
    and the eager function is used from then on, with the same values up to float rounding.
    """
    global _eager_only
    if not compiled or _eager_only:
        return psi(a, b, alpha)
    try:
        return _compiled_psi()(a, b, alpha)
    except Exception as exc:  # torch._dynamo / inductor raise many types; any of them means "run eager"
        _eager_only = True
        warnings.warn(f"torch.compile of the warp error failed ({type(exc).__name__}: {exc}); using eager mode",
                      RuntimeWarning, stacklevel=2)
        return psi(a, b, alpha)

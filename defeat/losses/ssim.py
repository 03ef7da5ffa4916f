"""Structural similarity on 3x3 windows (Wang et al. 2004), as used by monodepth2 and DeFeat-Net."""
from __future__ import annotations

import torch
import torch.nn.functional as F

C1 = 0.01 ** 2
C2 = 0.03 ** 2


def _window_mean(x: torch.Tensor) -> torch.Tensor:
    """3x3 box mean with reflection padding: same size out, every window fully inside the image.

    A depthwise convolution rather than ``avg_pool2d``: on CPU its forward and backward are faster
    for the same sums, and SSIM's five means go through it as one stacked call.
    """
    C = x.shape[1]
    weight = torch.full((C, 1, 3, 3), 1.0 / 9.0, dtype=x.dtype, device=x.device)
    return F.conv2d(F.pad(x, (1, 1, 1, 1), mode="reflect"), weight, groups=C)


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM map between two images or feature maps.

    Uses uniform 3x3 windows on reflection-padded inputs and (biased) window variances,
    ``SSIM = (2 mu_x mu_y + C1)(2 s_xy + C2) / ((mu_x^2 + mu_y^2 + C1)(s_x^2 + s_y^2 + C2))``
    with ``C1 = 0.01^2`` and ``C2 = 0.03^2`` (dynamic range 1). Not clamped.

    Args:
        x, y: (B, C, H, W) with H, W >= 2 (reflection padding needs two pixels).
    Returns:
        (B, C, H, W) SSIM values, 1 where the windows match exactly.
    """
    if x.shape != y.shape:
        raise ValueError(f"ssim inputs must match, got {tuple(x.shape)} and {tuple(y.shape)}")
    mu_x, mu_y, xx, yy, xy = _window_mean(torch.cat([x, y, x * x, y * y, x * y], dim=1)).chunk(5, dim=1)
    var_x = xx - mu_x * mu_x
    var_y = yy - mu_y * mu_y
    cov = xy - mu_x * mu_y
    num = (2 * mu_x * mu_y + C1) * (2 * cov + C2)
    den = (mu_x * mu_x + mu_y * mu_y + C1) * (var_x + var_y + C2)
    return num / den

"""A descriptor nobody trained, scored like FeatNet: the normalised grey patch around each pixel.

Why: ``defeat.diagnose``'s two feature scores (positional share, true match against the same pixel) have
targets, and whether a target is out of reach of *any* local descriptor on a given sequence or only of the
network is a different question. The patch (grey values of the (2r+1)^2 window, mean removed, unit length:
normalised cross-correlation) says what plain local appearance reaches on the same frames and matches.

Patch maps of a whole diagnose batch would take hundreds of MB, so ``defeat.diagnose`` makes them a frame or a
pair at a time and accumulates the positional share (:func:`streamed_positional_share`).
"""
from __future__ import annotations

from typing import Iterable

import torch
import torch.nn.functional as F

PATCH_RADIUS = 3   # 7x7 patches
FLAT = 1e-6        # a window whose centred grey values have a smaller norm is flat (rounding, not texture)


def patch_descriptors(images: torch.Tensor, radius: int = PATCH_RADIUS) -> torch.Tensor:
    """(B, 3, H, W) images -> (B, (2r+1)^2, H, W) grey patches, mean removed and L2-normalised per pixel.

    The window is padded by replicating the border; a flat window (contrast under ``FLAT``) gives the zero vector.
    """
    grey = images.mean(dim=1, keepdim=True)
    k = 2 * radius + 1
    B, _, H, W = grey.shape
    patches = F.unfold(F.pad(grey, (radius,) * 4, mode="replicate"), k).view(B, k * k, H, W)
    centred = patches - patches.mean(dim=1, keepdim=True)
    norm = centred.norm(dim=1, keepdim=True)
    return torch.where(norm > FLAT, centred / norm.clamp(min=FLAT), torch.zeros_like(centred))


def streamed_positional_share(maps: Iterable[torch.Tensor]) -> float:
    """``defeat.diagnose.positional_share`` of descriptor maps given one (n, H, W) frame at a time.

    Between-pixel over total variance: with S1(p) = sum_t F_t(p), the total is sum ||F||^2 - N P ||mu||^2
    and the between-pixel part N sum_p ||S1(p) / N - mu||^2 (mu the mean descriptor, P pixels, N frames).
    """
    s1, s2, n = None, 0.0, 0
    for f in maps:
        f = f.double()
        s1 = f.clone() if s1 is None else s1 + f
        s2 += float((f * f).sum())
        n += 1
    if n < 2:
        raise ValueError(f"need descriptor maps of N >= 2 frames, got {n}")
    pixels = s1.shape[1] * s1.shape[2]
    mu = s1.sum(dim=(1, 2)) / (n * pixels)
    total = s2 - n * pixels * float(mu @ mu)
    if total <= 0.0:
        return 0.0
    between = n * float(((s1 / n - mu[:, None, None]) ** 2).sum())
    return between / total

"""Layout penalty: descriptors of different places should not agree at the same pixel (not in the paper).

A descriptor that codes where a pixel lies in the frame, or a road scene's usual layout (sky above, road
below, facades at the sides), agrees across unrelated images at the same pixel. The images of a training
batch show different places, so that agreement is measurable without any ground truth: with ``G_b(p)`` the
descriptors of image b less the batch's mean descriptor, the penalty is the mean over pixels p and ordered
pairs of different images (b, b') of ``<G_b(p), G_b'(p)>``, clamped at zero. Over the descriptors' variance
V it is ``(B s - 1) / (B - 1)``, s the positional share of the same B maps
(:func:`eval.feature_diagnostics.positional_share`): zero where s is 1/B, what unrelated images give.
"""
from __future__ import annotations

import torch


def layout_covariance(f: torch.Tensor) -> torch.Tensor:
    """Mean same-pixel inner product of centred descriptors of different images.

    Args:
        f: (B, n, H, W) descriptor maps of B >= 2 images of different places.
    Returns:
        scalar ``mean_{p, b != b'} <f_b(p) - mu, f_b'(p) - mu>`` (mu the mean over images and pixels); it is
        computed from the per-pixel sum over images, ``||sum_b G_b||^2 - sum_b ||G_b||^2``, not by pairs.
    """
    B, _, H, W = f.shape
    if B < 2:
        raise ValueError(f"layout_covariance needs descriptors of B >= 2 images, got {tuple(f.shape)}")
    g = f - f.mean(dim=(0, 2, 3), keepdim=True)
    total = g.sum(dim=0)
    cross = (total * total).sum() - (g * g).sum()
    return cross / (B * (B - 1) * H * W)


def layout_penalty(f: torch.Tensor) -> torch.Tensor:
    """:func:`layout_covariance` clamped at zero (images that disagree more than chance are not rewarded)."""
    return layout_covariance(f).clamp(min=0.0)

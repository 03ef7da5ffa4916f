"""Cross-domain feature consistency: the pixel-wise contrastive loss across aligned day/night frames.

The paper's stated limitation (section 5) is that nothing in its self-supervised losses ties the
features of one place under two conditions together: correspondences come from depth and pose
*within* a sequence, so each condition is learned on its own. Its proposed remedy, "cross-domain
consistency as an additional training constraint", needs frames of two conditions with known
relative pose and depth. The synthetic world renders exactly that (same town, day and night runs,
depth and poses in one world frame), so the same eq. 7-8 loss is applied to the pixels of a day
frame and their correspondences in the nearest night frame.

Correspondences are those of eq. 4-6 (:func:`defeat.geometry.correspondence_map_with_depth`) with the
ground-truth depth of frame a and ``T_b_a``, kept where frame b sees the same surface: the depth
the point has in camera b agrees with frame b's own depth there to ``depth_tol`` (relative), which
removes pixels occluded in b. Positives are subsampled and negatives mined as in the
self-supervised term.
"""
from __future__ import annotations

import torch

from ..geometry import bilinear_sample, correspondence_map_with_depth, pixel_grid
from .contrastive import ContrastiveTerms, pixelwise_contrastive
from .mining import mine_negatives, sample_positives


def aligned_correspondences(depth_a: torch.Tensor, depth_b: torch.Tensor, T_b_a: torch.Tensor, K: torch.Tensor,
                            depth_tol: float = 0.05, max_depth: float = float("inf")
                            ) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each pixel of frame a lands in frame b, and whether b sees that surface.

    Args:
        depth_a, depth_b: (B, 1, H, W) depth of both frames (same units as ``T_b_a``); <= 0 is invalid.
        T_b_a: (B, 4, 4) maps camera a into camera b.
        K: (B, 3, 3) intrinsics at (H, W), shared by both frames.
        depth_tol: largest relative difference between the point's depth in camera b and ``depth_b``
            sampled at its projection.
        max_depth: pixels of frame a deeper than this are left out (sky, far background).
    Returns:
        pix: (B, H, W, 2) coordinates ``(u, v)`` in frame b.
        valid: (B, 1, H, W) bool.
    """
    if depth_a.shape != depth_b.shape or depth_a.ndim != 4 or depth_a.shape[1] != 1:
        raise ValueError(f"depth_a and depth_b must both be (B, 1, H, W), got {tuple(depth_a.shape)} "
                         f"and {tuple(depth_b.shape)}")
    pix, z_b, valid = correspondence_map_with_depth(depth_a, T_b_a, K)
    seen = bilinear_sample(depth_b, pix)
    ok_a = (depth_a > 0) & (depth_a <= max_depth)
    visible = (seen > 0) & ((z_b - seen).abs() <= depth_tol * seen)
    return pix, valid & ok_a & visible


def cross_domain_contrastive(f_a: torch.Tensor, f_b: torch.Tensor, pix: torch.Tensor, valid: torch.Tensor,
                             max_positives: int = 3000, n_negatives: int = 10, margin: float = 0.5,
                             mining: str = "global+local", local_radius: tuple[float, float] = (3.0, 25.0),
                             global_min_dist: float = 25.0, generator: torch.Generator | None = None
                             ) -> ContrastiveTerms:
    """Eq. 7-8 between frame a's features and frame b's at the aligned correspondences.

    Args:
        f_a, f_b: (B, n, H, W) L2-normalised features of frames a and b.
        pix, valid: from :func:`aligned_correspondences` at the features' resolution.
        max_positives: positives per image pair, drawn uniformly from the valid pixels.
        n_negatives, margin, mining, local_radius, global_min_dist: as in the self-supervised term.
        generator: randomness for positive subsampling and mining.
    Returns:
        :class:`ContrastiveTerms`; ``.loss`` is the mean over positives + mean over negatives.
    """
    B, _, H, W = f_a.shape
    if f_b.shape != f_a.shape or pix.shape != (B, H, W, 2) or valid.shape != (B, 1, H, W):
        raise ValueError(f"cross_domain_contrastive: features {tuple(f_a.shape)} / {tuple(f_b.shape)}, "
                         f"correspondences {tuple(pix.shape)}, valid {tuple(valid.shape)} do not agree")
    order, pos_valid = sample_positives(valid.reshape(B, H * W), max_positives, generator)
    src = pixel_grid(B, H, W, dtype=torch.long, device=f_a.device).reshape(B, H * W, 2)
    src_pix = src.gather(1, order[..., None].expand(-1, -1, 2))
    tgt_pix = pix.detach().reshape(B, H * W, 2).gather(1, order[..., None].expand(-1, -1, 2))
    neg_pix, neg_valid = mine_negatives(tgt_pix, H, W, n_negatives, mining, generator, local_radius, global_min_dist)
    return pixelwise_contrastive(f_a, f_b, src_pix, tgt_pix, pos_valid, neg_pix, neg_valid, margin)

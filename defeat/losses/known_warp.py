"""Known-warp positives: the pixel-wise contrastive loss (eq. 7-8) between a frame and a warped copy of it.

Why: with consecutive frames as the only positives (median flow a few pixels), a dense descriptor
that encodes *where* a pixel is rather than *what* it shows satisfies most positives and stays
there (the correspondences of small-baseline video barely move). A second view of the same frame
under a random similarity transform (rotation, scale, shifts of up to a quarter of the image) and
a night-style photometric change has correspondences known exactly, without depth, pose or any
ground truth, and far from the same pixel: position no longer identifies a match, appearance must.
It is self-supervised in the same sense as the paper's losses (the image alone defines it).

The warp maps pixel ``p`` of the source to ``q = A p + t`` in the warped view; the warped view
samples the source at ``A^-1 (q - t)`` (zeros outside). Positives are source pixels whose ``q`` lies
inside the view, negatives are mined around ``q`` in the warped view exactly as for the video
positives (:func:`defeat.losses.mining.mine_negatives`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..geometry import pixel_grid, pixels_to_grid
from .contrastive import ContrastiveTerms, other_image_negatives, pixelwise_contrastive
from .mining import mine_negatives, sample_positives


@dataclass(frozen=True)
class WarpRange:
    """Ranges of the random similarity transform (uniform)."""

    max_rot_deg: float = 10.0
    scale: tuple[float, float] = (0.8, 1.25)
    max_shift: float = 0.25   # fraction of the image width / height


def random_similarity(B: int, H: int, W: int, g: torch.Generator, r: WarpRange = WarpRange()) -> torch.Tensor:
    """(B, 2, 3) float64 pixel-coordinate transforms ``q = A p + t``, about the image centre.

    Args:
        g: CPU generator of every draw.
    """
    rot = torch.deg2rad((2 * torch.rand(B, generator=g, dtype=torch.float64) - 1) * r.max_rot_deg)
    lo, hi = math.log(r.scale[0]), math.log(r.scale[1])
    s = torch.exp(lo + (hi - lo) * torch.rand(B, generator=g, dtype=torch.float64))
    shift = (2 * torch.rand(B, 2, generator=g, dtype=torch.float64) - 1) * r.max_shift
    shift = shift * torch.tensor([W, H], dtype=torch.float64)
    c, si = torch.cos(rot) * s, torch.sin(rot) * s
    A = torch.stack([torch.stack([c, -si], -1), torch.stack([si, c], -1)], 1)   # (B, 2, 2)
    centre = torch.tensor([(W - 1) / 2, (H - 1) / 2], dtype=torch.float64)
    t = centre + shift - (A @ centre)
    return torch.cat([A, t[..., None]], dim=-1)


def apply_warp(M: torch.Tensor, pix: torch.Tensor) -> torch.Tensor:
    """``q = A p + t`` for (B, 2, 3) ``M`` and (B, ..., 2) pixels -> (B, ..., 2)."""
    B = M.shape[0]
    flat = pix.reshape(B, -1, 2).to(M.dtype)
    q = flat @ M[:, :, :2].transpose(1, 2) + M[:, None, :, 2]
    return q.reshape(pix.shape)


def invert_warp(M: torch.Tensor) -> torch.Tensor:
    """Inverse of (B, 2, 3) similarity/affine transforms: ``p = A^-1 (q - t)``."""
    A_inv = torch.linalg.inv(M[:, :, :2])
    return torch.cat([A_inv, -(A_inv @ M[:, :, 2:])], dim=-1)


FILLS = ("zeros", "reflection")


def warp_image(images: torch.Tensor, M: torch.Tensor, fill: str = "zeros") -> torch.Tensor:
    """The warped view: (B, C, H, W) -> (B, C, H, W), ``out(q) = images(A^-1 (q - t))``.

    Outside the frame the view is zeros, or with ``fill="reflection"`` the frame mirrored at its edges: a
    black margin marks where the frame's content ends, and a descriptor can code position relative to it,
    which the view's positives then reward.
    """
    if fill not in FILLS:
        raise ValueError(f"unknown known-warp fill {fill!r}; expected one of {FILLS}")
    B, _, H, W = images.shape
    q = pixel_grid(B, H, W, dtype=torch.float64, device=images.device)
    src = apply_warp(invert_warp(M).to(images.device), q)
    grid = pixels_to_grid(src, H, W).to(images.dtype)
    return F.grid_sample(images, grid, mode="bilinear", padding_mode=fill, align_corners=False)


def _inside(pix: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """(..., 2) pixel coordinates (u, v) -> (...) bool: within the pixel centres of an (H, W) image."""
    return (pix[..., 0] >= 0) & (pix[..., 0] <= W - 1) & (pix[..., 1] >= 0) & (pix[..., 1] <= H - 1)


def shows_frame(M: torch.Tensor, pix: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """(B, ..., 2) pixels of the warped views -> (B, ...) bool: the view shows the frame there (not the fill)."""
    return _inside(apply_warp(invert_warp(M).to(pix.device), pix.to(torch.float64)), H, W)


def known_warp_contrastive(f_src: torch.Tensor, f_warp: torch.Tensor, M: torch.Tensor, max_positives: int,
                           n_negatives: int, margin: float, mining: str, local_radius: tuple[float, float],
                           global_min_dist: float, generator: torch.Generator | None,
                           positive_margin: float = 0.0, fill: str = "zeros",
                           other_negatives: int = 0, other_margin: float | None = None,
                           compiled: bool = False) -> ContrastiveTerms:
    """Eq. 7-8 between features of frames and of their warped views.

    Args:
        f_src: (B, n, H, W) features of the frames.
        f_warp: (B, n, H, W) features of ``warp_image(frames, M)``.
        M: (B, 2, 3) the transforms that made the warped views.
        max_positives: positives drawn per image among the source pixels that land inside the view.
        fill: how the views were filled outside the frame (:func:`warp_image`); with "reflection" the
            negatives that fall on the mirrored margin are left out (it may show the match itself, mirrored).
        other_negatives: per positive, this many more negatives in another frame of the batch near the
            source pixel (:func:`defeat.losses.contrastive.other_image_negatives`, within the local radius),
            with the margin ``other_margin`` (None: ``margin``).
        compiled: the negatives' hinge through ``torch.compile`` (as :func:`pixelwise_contrastive`).
    Returns:
        the positive and negative sums and counts.
    """
    B, _, H, W = f_src.shape
    src = pixel_grid(B, H, W, dtype=torch.long, device=f_src.device).reshape(B, H * W, 2)
    q = apply_warp(M.to(f_src.device), src.double())
    inside = _inside(q, H, W)
    order, pos_valid = sample_positives(inside, max_positives, generator)
    src_pix = src.gather(1, order[..., None].expand(-1, -1, 2))
    tgt_pix = q.gather(1, order[..., None].expand(-1, -1, 2)).to(f_src.dtype)
    neg_pix, neg_valid = mine_negatives(tgt_pix, H, W, n_negatives, mining, generator, local_radius, global_min_dist)
    if fill != "zeros":
        neg_valid = neg_valid & shows_frame(M, neg_pix, H, W)
    other = other_image_negatives(f_src, src_pix, other_negatives, local_radius[1], generator)
    return pixelwise_contrastive(f_src, f_warp, src_pix, tgt_pix, pos_valid, neg_pix, neg_valid, margin,
                                 positive_margin, other, other_margin, compiled)

"""Pixel-wise contrastive loss (eq. 7-8; Choy et al. 2016, Schmidt et al. 2017, Spencer et al. 2019).

Eq. 8 sums ``l(Y(p1, p2), F_t(p1), F_{t+k}(p2))`` over all pixel pairs, with ``Y`` marking each
pair positive (a correspondence from eq. 6), negative (mined, see :mod:`.mining`) or ignored.
Only the labelled pairs contribute, so the loss is evaluated on those lists directly. The value
used for training is the official code's normalisation, mean over positive terms + mean over
negative terms (:attr:`ContrastiveTerms.loss`); the raw eq. 8 sums are kept for checking.

Coordinates are detached: the features learn from the geometry while depth and pose learn from
the warp losses. Target features are sampled bilinearly at sub-pixel correspondences; integer
(source pixel, mined negative) coordinates are plain look-ups.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..geometry import bilinear_sample
from .compiled import CompiledOrEager
from .mining import mine_negatives


@dataclass
class ContrastiveTerms:
    """Sums and counts of eq. 7 terms; ``loss`` is the mean-normalised value."""

    pos_sum: torch.Tensor
    neg_sum: torch.Tensor
    n_pos: torch.Tensor
    n_neg: torch.Tensor

    @property
    def total_sum(self) -> torch.Tensor:
        """Eq. 8 as written: the plain sum over all labelled pairs."""
        return self.pos_sum + self.neg_sum

    @property
    def loss(self) -> torch.Tensor:
        """Mean over positives + mean over negatives (0 for an empty set)."""
        return self.pos_sum / self.n_pos.clamp(min=1) + self.neg_sum / self.n_neg.clamp(min=1)


def _features_at(feats: torch.Tensor, pix: torch.Tensor) -> torch.Tensor:
    """Features at (B, h, w, 2) pixel coordinates -> (B, h, w, n).

    Integer coordinates are looked up directly (same values as bilinear sampling at pixel
    centres, but a much cheaper backward: rows are accumulated instead of grid_sample's scatter);
    float coordinates are sampled bilinearly. Integer coordinates must lie inside the map. The
    look-up is ``index_select``, whose backward on the CPU is an ``index_add``: faster than advanced
    indexing's accumulating ``index_put`` for the loss's millions of rows (docs/experiments.md).
    """
    if pix.dtype.is_floating_point:
        return bilinear_sample(feats, pix.detach()).permute(0, 2, 3, 1)
    B, n, H, W = feats.shape
    u, v = pix[..., 0], pix[..., 1]
    if bool(((u < 0) | (u >= W) | (v < 0) | (v >= H)).any()):
        raise ValueError(f"integer feature coordinates must lie inside the {H}x{W} map")
    rows = (torch.arange(B, device=pix.device).view(B, 1, 1) * H + v) * W + u
    table = feats.permute(0, 2, 3, 1).reshape(B * H * W, n)
    return table.index_select(0, rows.reshape(-1)).view(*rows.shape, n)


def pixelwise_contrastive(f_src: torch.Tensor, f_tgt: torch.Tensor, src_pix: torch.Tensor,
                          tgt_pix: torch.Tensor, pos_valid: torch.Tensor, neg_pix: torch.Tensor,
                          neg_valid: torch.Tensor, margin: float = 0.5,
                          positive_margin: float = 0.0,
                          other: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
                          other_margin: float | None = None, compiled: bool = False) -> ContrastiveTerms:
    """Positive term ``max(0, d - m_p)^2 / 2`` and negative term ``max(0, m - d)^2 / 2``, ``d = ||f1 - f2||``.

    With ``m_p = 0`` (the paper's eq. 7) the positive term is ``d^2 / 2``.

    Args:
        f_src: (B, n, H, W) features of frame t (F_t).
        f_tgt: (B, n, H', W') features of the support frame (F_{t+k}).
        src_pix: (B, P, 2) pixels ``p1 = (u, v)`` in frame t.
        tgt_pix: (B, P, 2) their correspondences ``c`` in frame t+k (sub-pixel allowed).
            Integer-typed coordinates are looked up exactly; float ones are sampled bilinearly.
        pos_valid: (B, P) bool, which rows are real positives (padding otherwise).
        neg_pix: (B, P, N, 2) negatives in frame t+k paired with ``p1`` of the same row.
        neg_valid: (B, P, N) bool; negatives of invalid positives are ignored too.
        margin: m.
        positive_margin: m_p; positives closer than this pull no further (a double-margin contrastive loss:
            the constant pull of eq. 7 on every positive favours smooth descriptors).
        other: optional negatives from other maps, ``(f_other (B, n, H'', W''), other_pix (B, P, M, 2),
            other_valid (B, P, M))``, paired with ``p1`` of the same row and pooled with the mined ones
            (:func:`other_image_negatives`).
        other_margin: the margin of those negatives (None: ``margin``).
        compiled: the negatives' hinge through ``torch.compile`` (:class:`~.compiled.CompiledOrEager`).
    Returns:
        :class:`ContrastiveTerms` (sums are over valid pairs; counts as float tensors).
    """
    B, P = pos_valid.shape
    f1 = _features_at(f_src, src_pix[:, :, None, :])      # (B, P, 1, n)
    f2 = _features_at(f_tgt, tgt_pix[:, :, None, :])      # (B, P, 1, n)
    fn = _features_at(f_tgt, neg_pix)                     # (B, P, N, n)

    pos_w = pos_valid.to(f1.dtype)
    neg_w = (neg_valid & pos_valid[:, :, None]).to(f1.dtype)

    d2_pos = ((f1 - f2) ** 2).sum(dim=-1)[..., 0]
    if positive_margin > 0:
        pos_terms = 0.5 * (d2_pos.clamp(min=1e-12).sqrt() - positive_margin).clamp(min=0.0) ** 2
    else:
        # 0.5 d^2 straight from the squared norm: no sqrt, so no infinite gradient at d = 0.
        pos_terms = 0.5 * d2_pos
    neg_sum, n_neg = _NEGATIVE_SUMS(f1, fn, neg_w, margin, compiled=compiled)
    if other is not None:
        f_other, other_pix, other_valid = other
        o_sum, o_n = _NEGATIVE_SUMS(f1, _features_at(f_other, other_pix),
                                    (other_valid & pos_valid[:, :, None]).to(f1.dtype),
                                    margin if other_margin is None else other_margin, compiled=compiled)
        neg_sum, n_neg = neg_sum + o_sum, n_neg + o_n
    return ContrastiveTerms(pos_sum=(pos_terms * pos_w).sum(), neg_sum=neg_sum, n_pos=pos_w.sum(), n_neg=n_neg)


def _negative_sums(f1: torch.Tensor, fn: torch.Tensor, weight: torch.Tensor, margin: float
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Sum of ``max(0, m - d)^2 / 2`` over (B, P, N) weighted pairs of (B, P, 1, n) anchors and (B, P, N, n)
    negatives, and the pairs' count."""
    d_neg = ((f1 - fn) ** 2).sum(dim=-1).clamp(min=1e-12).sqrt()
    return (0.5 * (margin - d_neg).clamp(min=0.0) ** 2 * weight).sum(), weight.sum()


# Every anchor's negatives: a chain of elementwise passes over (B, P, N, n) tensors, memory-bound in eager mode.
_NEGATIVE_SUMS = CompiledOrEager(_negative_sums, "the contrastive hinge")


def other_image_negatives(f_src: torch.Tensor, src_pix: torch.Tensor, n: int, radius: float,
                          generator: torch.Generator | None
                          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
    """Negatives for anchors ``p1`` in another image of the batch (the one before, cyclically), within
    ``radius`` px of ``p1`` itself.

    Why: the images of a batch show different places, and a descriptor that codes where a pixel lies in
    the frame, or in the usual layout of a road scene (sky above, road below), matches there just as well
    as at the true match; the other frames' pixels at the same place in the image are where such a code
    fails, and nothing in the video or known-warp pairs asks for that. Self-supervised: no ground truth is
    read, only the assumption that two samples of a batch are different places.

    Args:
        f_src: (B, n, H, W) features of the anchors' frames.
        src_pix: (B, P, 2) integer anchors ``p1``.
        n: negatives per anchor (0: none).
    Returns:
        ``other`` for :func:`pixelwise_contrastive` (the features rolled by one sample, the negatives'
        (B, P, n, 2) integer pixels and validity), or None when ``n`` is 0 or the batch holds one image.
    """
    B, _, H, W = f_src.shape
    if n <= 0 or B < 2:
        return None
    pix, valid = mine_negatives(src_pix.float(), H, W, n, "local", generator, (0.0, float(radius)))
    return f_src.roll(1, dims=0), pix, valid

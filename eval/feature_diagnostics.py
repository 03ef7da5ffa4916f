"""Has a dense descriptor network learned appearance, or a code of pixel position?

Learned dense descriptors trained on small-baseline pairs can collapse into a function of the
pixel position alone: then the same pixel of two frames always matches best, a small-baseline
warp loss is minimal at zero motion, and every matching result built on the descriptors is
meaningless. Two numbers tell the two apart:

- ``positional_share``: the fraction of the descriptor variance that pixel position explains
  (near 1: a positional code; descriptors that follow the scene give roughly 1/N plus the
  scene's own structure, for N frames).
- ``true_match_rate``: how often the ground-truth match is closer in descriptor space than the
  same pixel of the other frame, over correspondences that moved more than a few pixels
  (a positional code loses every time: 0; descriptors of appearance win nearly always).
- ``descriptor_spread``: how far unit descriptors spread over the sphere, half the mean squared
  distance between two of them drawn at random (0: all one vector; 1: mean zero). A contrastive
  margin means something only at the scale the descriptors spread to.

These are the bench's reference implementations (pure numpy); ``defeat.diagnose`` computes the
same quantities from a checkpoint and the bench scores what it writes.
"""
from __future__ import annotations

import numpy as np

from .features import sample_descriptors


def positional_share(desc: np.ndarray) -> float:
    """Between-pixel variance over total variance of descriptor maps ``desc`` (N, n, H, W).

    With mu the mean descriptor over all frames and pixels and m(p) = mean_t F_t(p):
    ``N * sum_p ||m(p) - mu||^2 / sum_{t,p} ||F_t(p) - mu||^2`` (the one-way ANOVA share of the
    pixel grouping; in [0, 1]). Zero total variance (all descriptors equal) gives 0.
    """
    F = np.asarray(desc, dtype=np.float64)
    if F.ndim != 4 or F.shape[0] < 2:
        raise ValueError(f"need descriptor maps (N, n, H, W) of N >= 2 frames, got {F.shape}")
    mu = F.mean(axis=(0, 2, 3), keepdims=True)
    total = float(((F - mu) ** 2).sum())
    if total <= 0.0:
        return 0.0
    between = F.shape[0] * float(((F.mean(axis=0, keepdims=True) - mu) ** 2).sum())
    return between / total


def descriptor_spread(desc: np.ndarray) -> float:
    """``1 - ||mean descriptor||^2`` of unit descriptor maps ``desc`` (N, n, H, W), in [0, 1].

    For unit vectors this is half the mean squared distance ``E ||a - b||^2 / 2`` between two descriptors
    drawn independently (with replacement) from all frames and pixels.
    """
    F = np.asarray(desc, dtype=np.float64)
    if F.ndim != 4 or F.size == 0:
        raise ValueError(f"need descriptor maps (N, n, H, W), got {F.shape}")
    norms = np.sqrt((F * F).sum(axis=1))
    if not np.allclose(norms, 1.0, atol=1e-3):
        raise ValueError(f"descriptor_spread needs unit descriptors, got norms in "
                         f"[{norms.min():.3g}, {norms.max():.3g}]")
    mean = F.mean(axis=(0, 2, 3))
    return float(1.0 - mean @ mean)


def true_match_counts(f_a: np.ndarray, f_b: np.ndarray, src: np.ndarray, dst: np.ndarray,
                      min_flow: float = 5.0) -> tuple[int, int]:
    """(wins, considered) of :func:`true_match_rate`, for pooling over frame pairs.

    Args:
        f_a, f_b: (n, H, W) descriptor maps of the two frames.
        src, dst: (P, 2) float pixel coordinates (u, v) of ground-truth matches a -> b, in the maps' pixels.
        min_flow: only pairs with ``|dst - src| > min_flow`` px count (below it the same pixel *is*
            nearly the true match).
    """
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1:] != (2,):
        raise ValueError(f"src and dst must both be (P, 2), got {src.shape} and {dst.shape}")
    if np.shape(f_a) != np.shape(f_b) or np.ndim(f_a) != 3:
        raise ValueError(f"f_a and f_b must be equal (n, H, W) maps, got {np.shape(f_a)} and {np.shape(f_b)}")
    moved = np.linalg.norm(dst - src, axis=1) > min_flow
    src, dst = src[moved], dst[moved]
    if len(src) == 0:
        return 0, 0
    d_a = sample_descriptors(f_a, src)
    d_true = np.linalg.norm(d_a - sample_descriptors(f_b, dst), axis=1)
    d_same = np.linalg.norm(d_a - sample_descriptors(f_b, src), axis=1)
    return int((d_true < d_same).sum()), int(len(src))


def true_match_rate(f_a: np.ndarray, f_b: np.ndarray, src: np.ndarray, dst: np.ndarray,
                    min_flow: float = 5.0) -> float:
    """Fraction of ground-truth matches (flow > ``min_flow`` px) whose true match beats the same pixel.

    Counts ``||f_a(src) - f_b(dst)|| < ||f_a(src) - f_b(src)||`` (strictly: a tie is a loss) with
    bilinear sampling (:func:`eval.features.sample_descriptors`). Shapes as in
    :func:`true_match_counts`; NaN when no pair moved far enough.
    """
    wins, n = true_match_counts(f_a, f_b, src, dst, min_flow)
    return wins / n if n else float("nan")

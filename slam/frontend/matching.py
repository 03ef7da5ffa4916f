"""Descriptor matching: mutual nearest neighbour with Lowe's ratio test, optionally guided.

All distances are computed as one matrix product, so matching M x N descriptors costs
one (M, N) matrix; no Python loops over keypoints.
"""
from __future__ import annotations

from typing import Optional

import numpy as np
import torch

_BIT_TABLE = np.unpackbits(np.arange(256, dtype=np.uint8)[:, None], axis=1).astype(np.float32)  # (256, 8)


def distance_matrix(desc_a: np.ndarray, desc_b: np.ndarray, kind: str = "float") -> np.ndarray:
    """Pairwise descriptor distances.

    Args:
        desc_a: (M, D) float32 unit-norm, or (M, B) uint8 packed bits when ``kind == "binary"``.
        desc_b: (N, D) / (N, B) likewise.
        kind: "float" (Euclidean distance of unit vectors, sqrt(2 - 2 cos)) or "binary" (Hamming).

    Returns:
        (M, N) float32 distances.
    """
    if kind == "float":
        a = torch.from_numpy(np.ascontiguousarray(desc_a, dtype=np.float32))
        b = torch.from_numpy(np.ascontiguousarray(desc_b, dtype=np.float32))
        sq = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)
        return sq.clamp_min_(0.0).sqrt_().numpy()
    if kind == "binary":
        a = torch.from_numpy(_BIT_TABLE[np.asarray(desc_a, dtype=np.uint8)].reshape(len(desc_a), -1))  # (M, 8B)
        b = torch.from_numpy(_BIT_TABLE[np.asarray(desc_b, dtype=np.uint8)].reshape(len(desc_b), -1))
        # Hamming = |a| + |b| - 2 a.b for 0/1 vectors
        return (a.sum(1)[:, None] + b.sum(1)[None, :] - 2.0 * (a @ b.T)).numpy()
    raise ValueError(f"descriptor kind must be 'float' or 'binary', got {kind!r}")


def _match_distances(desc_a: np.ndarray, desc_b: np.ndarray, kind: str) -> torch.Tensor:
    """(M, N) float32 distances for matching: *squared* Euclidean for float descriptors (topk, argmin and
    the ratio test on squares need no sqrt of the whole matrix; only the two best per row are rooted)."""
    if kind != "float":
        return torch.from_numpy(np.ascontiguousarray(distance_matrix(desc_a, desc_b, kind), dtype=np.float32))
    a = torch.from_numpy(np.ascontiguousarray(desc_a, dtype=np.float32))
    b = torch.from_numpy(np.ascontiguousarray(desc_b, dtype=np.float32))
    return torch.addmm((a * a).sum(1)[:, None] + (b * b).sum(1)[None, :], a, b.T, alpha=-2.0).clamp_min_(0.0)


def _outside_radius(prior_pix: np.ndarray, kp_b: np.ndarray, radius: float) -> torch.Tensor:
    """(M, N) bool: b's keypoint j is farther than ``radius`` px from a's predicted position i
    (rows whose prior is NaN: nowhere, they search everywhere)."""
    prior = torch.from_numpy(np.asarray(prior_pix, dtype=np.float32).reshape(-1, 2))
    known = torch.isfinite(prior).all(1)
    prior = torch.where(known[:, None], prior, torch.zeros_like(prior))
    kb = torch.from_numpy(np.asarray(kp_b, dtype=np.float32).reshape(-1, 2))
    gap2 = (prior * prior).sum(1)[:, None] + (kb * kb).sum(1)[None, :] - 2.0 * prior @ kb.T
    return (gap2 > float(radius) ** 2) & known[:, None]


def match(desc_a: np.ndarray, desc_b: np.ndarray, kind: str = "float", ratio: float = 0.9,
          mutual: bool = True, prior_pix: Optional[np.ndarray] = None, radius: Optional[float] = None,
          kp_b: Optional[np.ndarray] = None, max_dist: Optional[float] = None) -> np.ndarray:
    """Match descriptors of image a to image b.

    A pair (i, j) is kept when j is i's nearest neighbour, the ratio d1/d2 of i's best to
    second-best distance is below ``ratio`` (d2 = inf when i has one candidate), and, with
    ``mutual``, i is also j's nearest neighbour. With ``prior_pix`` and ``radius`` (and
    ``kp_b``), candidates for i are only the b keypoints within ``radius`` px of
    ``prior_pix[i]`` (rows whose prior is NaN stay unconstrained).

    Args:
        desc_a: (M, D) descriptors of a.
        desc_b: (N, D) descriptors of b.
        kind: "float" or "binary".
        ratio: Lowe ratio threshold in (0, 1]; 1 disables the test.
        mutual: require mutual nearest neighbours.
        prior_pix: (M, 2) predicted positions of a's keypoints in image b, or None.
        radius: search radius in pixels around ``prior_pix``.
        kp_b: (N, 2) keypoint positions of b (needed with ``prior_pix``).
        max_dist: reject matches whose distance exceeds this.

    Returns:
        (K, 2) int64 index pairs (i into a, j into b), sorted by i.
    """
    m, n = len(desc_a), len(desc_b)
    if m == 0 or n == 0:
        return np.zeros((0, 2), dtype=np.int64)
    d = _match_distances(desc_a, desc_b, kind)
    if prior_pix is not None and radius is not None:
        if kp_b is None:
            raise ValueError("guided matching (prior_pix, radius) needs kp_b, the keypoints of image b")
        d.masked_fill_(_outside_radius(prior_pix, kp_b, radius), float("inf"))
    if n > 1:
        top = torch.topk(d, 2, dim=1, largest=False)
        d1, nn, d2 = top.values[:, 0], top.indices[:, 0], top.values[:, 1]
    else:
        d1, nn = d[:, 0], torch.zeros(m, dtype=torch.int64)
        d2 = torch.full((m,), float("inf"))
    if kind == "float":
        d1, d2 = d1.sqrt(), d2.sqrt()
    keep = torch.isfinite(d1)
    if ratio < 1.0:
        # d1 < ratio * d2: d2 = inf always passes, d1 = d2 = 0 fails
        keep &= d1 < ratio * d2
    if max_dist is not None:
        keep &= d1 <= max_dist
    if mutual:
        nn_b = torch.argmin(d, dim=0)
        keep &= nn_b[nn] == torch.arange(m)
    idx = torch.nonzero(keep).flatten()
    return torch.stack([idx, nn[idx]], dim=1).numpy().astype(np.int64)

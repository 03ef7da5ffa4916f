"""Dense-feature metrics of the SAND protocol (Spencer et al., CVPR 2019; DeFeat-Net Table 2).

For ground-truth correspondences src (image 1) -> dst (image 2):
- mu+ : mean descriptor distance of the true matches,
- mu- : mean distance from the source descriptor to negatives in image 2,
- AUC : probability that a negative is farther than the true match of the
        same source point (ties count 1/2).
- top-1 (`top1_rate`): share of source points whose true match is nearer than
        every one of a frame's worth of candidates (what a nearest-neighbour
        matcher over a whole frame needs).
Global negatives lie anywhere in image 2, local ones within `local_radius`
(25 px) of the true match. The distance-level core (`sand_from_distances`)
takes any descriptor distance: L2 of float descriptors or Hamming of binary
ones (ORB), so classical descriptors computed at the same points compare fairly.
"""
from __future__ import annotations

import numpy as np


def sand_from_distances(d_pos: np.ndarray, d_neg: np.ndarray) -> tuple[float, float, float]:
    """(mu_pos, mu_neg, auc) from positive distances `(M,)` and negative distances `(M, J)`.

    NaN in `d_neg` marks a missing negative and is ignored.
    """
    d_pos = np.asarray(d_pos, dtype=np.float64)
    d_neg = np.asarray(d_neg, dtype=np.float64)
    if d_pos.ndim != 1 or d_neg.ndim != 2 or len(d_neg) != len(d_pos):
        raise ValueError(f"need d_pos (M,) and d_neg (M, J), got {d_pos.shape} and {d_neg.shape}")
    present = ~np.isnan(d_neg)
    if len(d_pos) == 0 or not present.any():
        raise ValueError("no positive / negative distances to score")
    farther = (d_neg > d_pos[:, None]) + 0.5 * (d_neg == d_pos[:, None])
    auc = float(farther[present].mean())
    return float(d_pos.mean()), float(d_neg[present].mean()), auc


def top1_rate(d_pos: np.ndarray, d_cand: np.ndarray) -> float:
    """Share of rows whose true match is strictly nearer than every one of its candidates: (M,), (M, K) -> [0, 1].

    Why: matching a keypoint among all of a frame's keypoints needs the true match to be the nearest of
    hundreds, which an AUC against a few negatives does not show (an AUC of 0.95 still leaves about 5 % of a
    thousand candidates nearer). NaN marks a missing candidate; a row with none is left out. Ties count
    against the match (a nearest-neighbour matcher cannot pick it).
    """
    d_pos = np.asarray(d_pos, dtype=np.float64)
    d_cand = np.asarray(d_cand, dtype=np.float64)
    if d_pos.ndim != 1 or d_cand.ndim != 2 or len(d_cand) != len(d_pos):
        raise ValueError(f"need d_pos (M,) and d_cand (M, K), got {d_pos.shape} and {d_cand.shape}")
    rows = ~np.isnan(d_cand).all(axis=1)
    if not rows.any():
        raise ValueError("no candidates to rank the true matches against")
    nearest = np.nanmin(d_cand[rows], axis=1)
    return float((d_pos[rows] < nearest).mean())


def hamming_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Bit differences of packed binary descriptors (uint8, last axis = bytes), broadcasting `a` and `b`."""
    a = np.asarray(a, dtype=np.uint8)
    b = np.asarray(b, dtype=np.uint8)
    return np.unpackbits(np.bitwise_xor(a, b), axis=-1).sum(axis=-1).astype(np.float64)


def l2_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance over the last axis, broadcasting `a` and `b`."""
    return np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64), axis=-1)


def sample_descriptors(F: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear samples `(..., n)` of the map `F` (n, H, W) at pixel coordinates `pts` (..., 2) = (u, v).

    Pixel centres sit at integer coordinates; outside the image the border value
    is used (the project's grid_sample convention). NaN points give NaN rows.
    """
    F = np.asarray(F, dtype=np.float64)
    n, h, w = F.shape
    pts = np.asarray(pts, dtype=np.float64)
    shape = pts.shape[:-1]
    p = pts.reshape(-1, 2)
    bad = np.isnan(p).any(axis=1)
    u = np.clip(np.where(bad, 0.0, p[:, 0]), 0, w - 1)
    v = np.clip(np.where(bad, 0.0, p[:, 1]), 0, h - 1)
    u0 = np.minimum(np.floor(u).astype(np.int64), w - 2) if w > 1 else np.zeros(len(u), np.int64)
    v0 = np.minimum(np.floor(v).astype(np.int64), h - 2) if h > 1 else np.zeros(len(v), np.int64)
    du, dv = u - u0, v - v0
    u1, v1 = np.minimum(u0 + 1, w - 1), np.minimum(v0 + 1, h - 1)
    flat = F.reshape(n, -1)
    out = (flat[:, v0 * w + u0] * ((1 - du) * (1 - dv)) + flat[:, v0 * w + u1] * (du * (1 - dv))
           + flat[:, v1 * w + u0] * ((1 - du) * dv) + flat[:, v1 * w + u1] * (du * dv)).T
    out[bad] = np.nan
    return out.reshape(*shape, n)


def sample_negatives(dst: np.ndarray, hw: tuple[int, int], n_neg: int, radius: float | None = None,
                     exclude_radius: float = 1.0, seed: int = 0, max_rounds: int = 50) -> np.ndarray:
    """Negative locations `(M, n_neg, 2)` (u, v) for true matches `dst` (M, 2) in an image of size `hw`.

    Global (`radius` None): integer pixels anywhere in the image. Local: the true
    match plus integer offsets within `radius`. Candidates closer than
    `exclude_radius` to the true match, or outside the image, are rejected and
    redrawn (up to `max_rounds` times); a row still short is padded with NaN.
    """
    h, w = hw
    dst = np.asarray(dst, dtype=np.float64)
    rng = np.random.default_rng(seed)
    m = len(dst)
    offsets = None
    if radius is not None:
        r = int(np.floor(radius))
        dx, dy = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1))
        offsets = np.stack([dx.ravel(), dy.ravel()], -1).astype(float)
        norm = np.linalg.norm(offsets, axis=1)
        offsets = offsets[(norm <= radius) & (norm >= exclude_radius)]
    picked = np.full((m, n_neg, 2), np.nan)
    count = np.zeros(m, np.int64)
    # Rejection sampling in rounds: rows near a corner keep only ~1/4 of their
    # local candidates, so they are redrawn until full (or the rounds run out).
    for _ in range(max_rounds):
        rows = np.flatnonzero(count < n_neg)
        if len(rows) == 0:
            break
        n_cand = 2 * n_neg
        if offsets is None:
            cand = np.stack([rng.integers(0, w, (len(rows), n_cand)),
                             rng.integers(0, h, (len(rows), n_cand))], -1).astype(float)
        else:
            cand = dst[rows, None, :] + offsets[rng.integers(0, len(offsets), (len(rows), n_cand))]
        ok = ((np.linalg.norm(cand - dst[rows, None, :], axis=-1) >= exclude_radius)
              & (cand[..., 0] >= 0) & (cand[..., 0] <= w - 1) & (cand[..., 1] >= 0) & (cand[..., 1] <= h - 1))
        slot = count[rows, None] + np.cumsum(ok, axis=1) - 1
        use = ok & (slot < n_neg)
        ri, ci = np.nonzero(use)
        picked[rows[ri], slot[ri, ci]] = cand[ri, ci]
        count[rows] = np.minimum(count[rows] + ok.sum(axis=1), n_neg)
    return picked


def sand_metrics(F1: np.ndarray, F2: np.ndarray, src: np.ndarray, dst: np.ndarray, n_neg: int = 20,
                 local_radius: float = 25.0, seed: int = 0) -> dict:
    """SAND metrics of dense descriptor maps `F1`, `F2` (n, H, W) on correspondences `src`, `dst` (M, 2).

    Distances are L2 between (bilinearly sampled) descriptors. Returns mu_pos,
    mu_neg_global, auc_global, mu_neg_local, auc_local.
    """
    F1, F2 = np.asarray(F1), np.asarray(F2)
    if F1.ndim != 3 or F1.shape[0] != F2.shape[0] or F2.ndim != 3:
        raise ValueError(f"descriptor maps must be (n, H, W) with equal n, got {F1.shape} and {F2.shape}")
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 2:
        raise ValueError(f"src and dst must both be (M, 2), got {src.shape} and {dst.shape}")
    d1 = sample_descriptors(F1, src)
    d_pos = l2_distance(d1, sample_descriptors(F2, dst))
    out = {"mu_pos": float(d_pos.mean())}
    for name, radius, s in (("global", None, seed), ("local", local_radius, seed + 1)):
        neg = sample_negatives(dst, F2.shape[1:], n_neg, radius, seed=s)
        d_neg = l2_distance(d1[:, None, :], sample_descriptors(F2, neg))
        _, mu_neg, auc = sand_from_distances(d_pos, d_neg)
        out[f"mu_neg_{name}"], out[f"auc_{name}"] = mu_neg, auc
    return out


def correspondences_from_depth(depth1: np.ndarray, K: np.ndarray, T_2_1: np.ndarray,
                               depth2: np.ndarray | None = None, occlusion_tol: float = 0.05,
                               stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth matches `src`, `dst` (M, 2) (u, v) from image 1's depth `(H, W)` and pose T_2_1.

    Every `stride`-th pixel with a positive finite depth is lifted with `K`
    (3, 3), moved into camera 2 and projected. Kept when in front of camera 2
    and inside image 2 (0 <= u <= W-1, 0 <= v <= H-1); with `depth2` also when
    not occluded: |z_2 - depth2[round(dst)]| <= occlusion_tol * depth2.
    """
    depth1 = np.asarray(depth1, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(T_2_1, dtype=np.float64)
    if depth1.ndim != 2 or K.shape != (3, 3) or T.shape != (4, 4):
        raise ValueError(f"need depth1 (H, W), K (3, 3), T_2_1 (4, 4); got {depth1.shape}, {K.shape}, {T.shape}")
    h, w = depth1.shape
    v, u = np.mgrid[0:h:stride, 0:w:stride]
    u, v, z = u.ravel().astype(float), v.ravel().astype(float), depth1[::stride, ::stride].ravel()
    keep = np.isfinite(z) & (z > 0)
    u, v, z = u[keep], v[keep], z[keep]
    rays = np.linalg.solve(K, np.stack([u, v, np.ones_like(u)]))
    X2 = T[:3, :3] @ (rays * z) + T[:3, 3:4]
    front = X2[2] > 1e-9
    proj = K @ X2[:, front]
    uv2 = (proj[:2] / proj[2]).T
    src = np.stack([u[front], v[front]], -1)
    z2 = X2[2, front]
    inside = (uv2[:, 0] >= 0) & (uv2[:, 0] <= w - 1) & (uv2[:, 1] >= 0) & (uv2[:, 1] <= h - 1)
    src, uv2, z2 = src[inside], uv2[inside], z2[inside]
    if depth2 is not None:
        depth2 = np.asarray(depth2, dtype=np.float64)
        if depth2.shape != (h, w):
            raise ValueError(f"depth2 must be {(h, w)}, got {depth2.shape}")
        # Nearest pixel, not bilinear: interpolating across a depth edge would invent surfaces.
        d2 = depth2[np.round(uv2[:, 1]).astype(int), np.round(uv2[:, 0]).astype(int)]
        visible = np.isfinite(d2) & (d2 > 0) & (np.abs(z2 - d2) <= occlusion_tol * d2)
        src, uv2 = src[visible], uv2[visible]
    return src, uv2

"""Keypoint detection and dense-descriptor sampling, vectorised.

Detectors return (M, 2) float32 sub-pixel positions (u, v), pixel centres at integers.
Night images are dark and flat, so the image detectors run on a contrast-normalised
(CLAHE) image and fall back to a regular grid when too few corners survive.
"""
from __future__ import annotations

from typing import Optional

import cv2
import numpy as np
import torch
import torch.nn.functional as F


def to_gray_u8(image: np.ndarray) -> np.ndarray:
    """(h, w, 3) float [0, 1] or uint8 RGB -> (h, w) uint8 grey."""
    img = image if image.dtype == np.uint8 else (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img


def contrast_normalise(gray: np.ndarray, clip_limit: float = 3.0, tiles: int = 8) -> np.ndarray:
    """CLAHE on an (h, w) uint8 image: lifts the local contrast of dark (night) frames."""
    return cv2.createCLAHE(clipLimit=float(clip_limit), tileGridSize=(tiles, tiles)).apply(gray)


def nms_peaks(score: np.ndarray, radius: int, threshold: float, border: int) -> tuple[np.ndarray, np.ndarray]:
    """Local maxima of an (h, w) score map over a (2r+1)^2 window, above ``threshold``.

    Returns:
        (M, 2) int64 positions (u, v) and (M,) their scores.
    """
    k = 2 * int(radius) + 1
    peak = (score >= cv2.dilate(score, np.ones((k, k), np.uint8))) & (score > threshold)
    if border > 0:
        peak[:border], peak[-border:], peak[:, :border], peak[:, -border:] = False, False, False, False
    v, u = np.nonzero(peak)
    return np.stack([u, v], axis=1).astype(np.int64), score[v, u]


def select_spread(pts: np.ndarray, scores: np.ndarray, hw: tuple[int, int], n: int, cells: tuple[int, int] = (4, 8)
                  ) -> np.ndarray:
    """Indices of at most ``n`` points, strongest first, at most ceil(n / cells) per grid cell.

    Spreading keypoints over the image keeps the pose well conditioned.
    """
    if len(pts) == 0:
        return np.zeros(0, dtype=np.int64)
    gy, gx = cells
    cell = (np.minimum(pts[:, 1] * gy // hw[0], gy - 1) * gx + np.minimum(pts[:, 0] * gx // hw[1], gx - 1))
    order = np.lexsort((-scores, cell))  # by cell, strongest first within a cell
    cell_sorted = cell[order]
    first = np.r_[0, np.flatnonzero(np.diff(cell_sorted)) + 1]
    rank = np.arange(len(order)) - np.repeat(first, np.diff(np.r_[first, len(order)]))
    cap = int(np.ceil(n / (gx * gy)))
    keep = order[rank < cap]
    keep = keep[np.argsort(-scores[keep], kind="stable")][:n]
    return keep


def subpixel_refine(score: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Quadratic fit of the score around integer peaks ``pts`` (M, 2) -> (M, 2) float32 positions."""
    h, w = score.shape
    u = np.clip(pts[:, 0], 1, w - 2)
    v = np.clip(pts[:, 1], 1, h - 2)
    c = score[v, u]
    du_den = 2 * c - score[v, u - 1] - score[v, u + 1]
    dv_den = 2 * c - score[v - 1, u] - score[v + 1, u]
    with np.errstate(divide="ignore", invalid="ignore"):
        du = np.where(du_den > 1e-12, (score[v, u + 1] - score[v, u - 1]) / (2 * du_den), 0.0)
        dv = np.where(dv_den > 1e-12, (score[v + 1, u] - score[v - 1, u]) / (2 * dv_den), 0.0)
    return np.stack([u + np.clip(du, -0.5, 0.5), v + np.clip(dv, -0.5, 0.5)], 1).astype(np.float32)


def grid_points(hw: tuple[int, int], step: int, border: int) -> np.ndarray:
    """(M, 2) float32 regular grid of positions, ``step`` px apart, ``border`` px from the edges."""
    us = np.arange(border, hw[1] - border, step, dtype=np.float32)
    vs = np.arange(border, hw[0] - border, step, dtype=np.float32)
    uu, vv = np.meshgrid(us, vs)
    return np.stack([uu.ravel(), vv.ravel()], 1)


def detect_corners(image: np.ndarray, n: int = 1000, nms_radius: int = 3, border: int = 8,
                   quality: float = 1e-3, clahe: bool = True, cells: tuple[int, int] = (4, 8),
                   min_keypoints: int = 150, grid_step: int = 12) -> np.ndarray:
    """Shi-Tomasi corners with NMS and grid spreading; grid fill-in when the image is too flat.

    Args:
        image: (h, w, 3) RGB float [0, 1] or uint8.
        n: maximum number of keypoints.
        quality: minimum score relative to the image's strongest corner.
        clahe: contrast-normalise first (needed at night).
        min_keypoints: below this many corners, grid points are added (dense descriptors can
            still match where a corner detector sees nothing).

    Returns:
        (M, 2) float32 positions.
    """
    gray = to_gray_u8(image)
    if clahe:
        gray = contrast_normalise(gray)
    score = cv2.cornerMinEigenVal(gray.astype(np.float32) / 255.0, blockSize=3, ksize=3)
    hw = gray.shape[:2]
    smax = float(score.max()) if score.size else 0.0
    pts, sc = nms_peaks(score, nms_radius, max(quality * smax, 1e-7), border)
    keep = select_spread(pts, sc, hw, n, cells)
    kp = subpixel_refine(score, pts[keep]) if len(keep) else np.zeros((0, 2), np.float32)
    if len(kp) < min_keypoints and grid_step > 0:
        grid = grid_points(hw, grid_step, border)
        if len(kp):  # keep grid points away from the corners already found
            d2 = ((grid[:, None] - kp[None]) ** 2).sum(-1).min(1)
            grid = grid[d2 > (grid_step / 2) ** 2]
        kp = np.concatenate([kp, grid[: max(0, n - len(kp))]], 0)
    return kp.astype(np.float32)


def descriptor_saliency(dense: torch.Tensor) -> torch.Tensor:
    """Distinctiveness of each pixel of a (n, h, w) unit-norm descriptor map: 1 - mean cosine to its 8 neighbours.

    Returns:
        (h, w) tensor; high where the descriptor differs from its surroundings.
    """
    x = F.pad(dense[None], (1, 1, 1, 1), mode="replicate")[0]
    h, w = dense.shape[1:]
    sims = [(dense * x[:, 1 + dy:1 + dy + h, 1 + dx:1 + dx + w]).sum(0)
            for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]
    return 1.0 - torch.stack(sims).mean(0)


def detect_saliency(dense: np.ndarray | torch.Tensor, n: int = 1000, nms_radius: int = 3, border: int = 8,
                    cells: tuple[int, int] = (4, 8)) -> np.ndarray:
    """Keypoints at the peaks of :func:`descriptor_saliency` of a (n, h, w) descriptor map."""
    d = torch.as_tensor(dense, dtype=torch.float32)
    score = descriptor_saliency(d).cpu().numpy().astype(np.float32)
    pts, sc = nms_peaks(score, nms_radius, 1e-6, border)
    keep = select_spread(pts, sc, score.shape, n, cells)
    return subpixel_refine(score, pts[keep]) if len(keep) else np.zeros((0, 2), np.float32)


def sample_descriptors(dense: np.ndarray | torch.Tensor, kp: np.ndarray,
                       size: Optional[tuple[int, int]] = None) -> np.ndarray:
    """Bilinear descriptors of a (n, h, w) map at (M, 2) sub-pixel positions, re-normalised.

    Uses grid_sample(align_corners=False, padding_mode="border") with x = (2u + 1) / W - 1
    (docs/architecture.md pixel convention), where (H, W) = ``size`` is the frame the keypoints are given in
    (default: the map's own). Keypoints found on a full-resolution image thus take their
    descriptors from a coarser network map without a resampling step.

    Returns:
        (M, n) float32 unit-norm.
    """
    d = torch.as_tensor(dense, dtype=torch.float32)
    n, h, w = d.shape
    if size is not None:
        h, w = int(size[0]), int(size[1])
    if len(kp) == 0:
        return np.zeros((0, n), np.float32)
    k = torch.as_tensor(np.asarray(kp, np.float32))
    grid = torch.stack([(2 * k[:, 0] + 1) / w - 1, (2 * k[:, 1] + 1) / h - 1], -1).view(1, 1, -1, 2)
    s = F.grid_sample(d[None], grid.to(d.device), mode="bilinear", padding_mode="border", align_corners=False)
    s = F.normalize(s[0, :, 0].T, dim=1)
    return s.cpu().numpy().astype(np.float32)


def detect(image: np.ndarray, dense: Optional[np.ndarray], method: str, **kw) -> np.ndarray:
    """Dispatch: method "corners" (image), "saliency" (descriptor map) or "grid"."""
    if method == "corners":
        return detect_corners(image, **kw)
    if method == "saliency":
        if dense is None:
            raise ValueError("keypoint method 'saliency' needs a dense descriptor map")
        kw = {k: v for k, v in kw.items() if k in ("n", "nms_radius", "border", "cells")}
        return detect_saliency(dense, **kw)
    if method == "grid":
        return grid_points(image.shape[:2], int(kw.get("grid_step", 12)), int(kw.get("border", 8)))
    raise ValueError(f"unknown keypoint method {method!r}: use 'corners', 'saliency' or 'grid'")

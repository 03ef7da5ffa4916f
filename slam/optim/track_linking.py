"""Long-range landmark tracks: match keyframes several keyframes apart and join their tracks.

Why: tracks grow only along the matches the tracker accepted (each keyframe to its reference and
``tracker.extra_edges`` predecessors, PnP inliers only), so a point seen through a whole slow turn
is split into many short tracks and the turn's scale rests on chained short baselines. Before the
final bundle adjustment each keyframe is matched to the earlier keyframes that should see the same
scene, guided by the current poses and depths, and the tracks are joined through those matches:
the adjustment then sees each point from every keyframe that observed it (lower ATE on KITTI 07
with SIFT; docs/experiments.md).

A track is a connected component of the graph whose nodes are (keyframe, keypoint) and whose
edges are the existing tracks and the new matches. A component that holds two keypoints of one
keyframe has a wrong match in it somewhere; it is not joined, its keypoints keep their old tracks.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ..frontend.matching import match
from ..geometry_est import backproject, inv_pose, project, sampson_distance, transform
from ..schema import TrackLinkingConfig
from ..types import Keyframe
from .local_ba import landmarks_of


@dataclass
class TrackLinks:
    """The joined tracks of some keyframes, as data: the keyframe store adopts them
    (slam.tracking.store.KeyframeStore.relink)."""

    landmarks: dict[int, np.ndarray]   # kf_id -> (M_k,) int64 landmark ids after the joins
    next_id: int                       # first free landmark id
    stats: dict                        # pairs, matches, conflicts, mean_length (see link_tracks)


def pair_matches(a: Keyframe, b: Keyframe, K: np.ndarray, hw: tuple[int, int], cfg: TrackLinkingConfig) -> np.ndarray:
    """(P, 2) keypoint pairs (index in a, index in b) that agree with the current poses; empty if
    the pair does not overlap.

    Only keypoints of a with depth take part: each is searched within ``radius`` of where the poses
    put it in b, must land within ``max_reproj_px`` of that prediction and within ``max_epipolar_px``
    of its epipolar line. (Depth-less keypoints matched along their epipolar lines and triangulated
    were tried: even with only multi-view-consistent tracks kept, KITTI 07 got worse.)
    """
    T_b_a = inv_pose(np.asarray(b.T_world_cam, np.float64)) @ np.asarray(a.T_world_cam, np.float64)
    kp_a = a.feats.keypoints.astype(np.float64)
    z = a.feats.kp_depth if a.feats.kp_depth is not None else np.full(len(kp_a), np.nan)
    uv = project(transform(T_b_a, backproject(kp_a, np.asarray(z, np.float64), K)), K)  # NaN: no depth or behind
    h, w = hw
    sel = np.flatnonzero((uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h))
    if len(sel) < cfg.min_overlap:
        return np.zeros((0, 2), np.int64)
    m = match(a.feats.descriptors[sel], b.feats.descriptors, a.feats.kind, cfg.ratio, True,
              prior_pix=uv[sel], radius=cfg.radius, kp_b=b.feats.keypoints)
    if not len(m):
        return m
    m[:, 0] = sel[m[:, 0]]
    kp_b = b.feats.keypoints[m[:, 1]].astype(np.float64)
    ok = sampson_distance(T_b_a, kp_a[m[:, 0]], kp_b, K) < cfg.max_epipolar_px
    ok &= np.linalg.norm(uv[m[:, 0]] - kp_b, axis=1) < cfg.max_reproj_px
    return m[ok]


def join_tracks(landmarks: list[np.ndarray], matches: list[tuple[int, int, np.ndarray]], next_id: int
                ) -> tuple[list[np.ndarray], int, int]:
    """Landmark ids after joining the tracks through ``matches``.

    Args:
        landmarks: per keyframe, the (M_k,) int64 landmark ids (-1: none).
        matches: ``(k_a, k_b, pairs (P, 2))``, keypoint pairs between keyframes k_a and k_b.
        next_id: first free landmark id.

    Returns:
        (new per-keyframe ids, next free id, number of components left unjoined because they hold
        one keyframe twice). A joined component takes the smallest old id in it, else a new one.
    """
    offs = np.cumsum([0] + [len(lm) for lm in landmarks])
    n_nodes = int(offs[-1])
    old = np.concatenate(landmarks) if landmarks else np.zeros(0, np.int64)
    kf_of = np.repeat(np.arange(len(landmarks)), np.diff(offs))
    has = np.flatnonzero(old >= 0)
    by_id = has[np.argsort(old[has], kind="stable")]
    same = old[by_id][1:] == old[by_id][:-1]
    src = [by_id[:-1][same]] + [offs[ka] + p[:, 0] for ka, kb, p in matches]
    dst = [by_id[1:][same]] + [offs[kb] + p[:, 1] for ka, kb, p in matches]
    src, dst = np.concatenate(src).astype(np.int64), np.concatenate(dst).astype(np.int64)
    graph = coo_matrix((np.ones(len(src)), (src, dst)), shape=(n_nodes, n_nodes))
    _, comp = connected_components(graph, directed=False)
    size = np.bincount(comp, minlength=n_nodes)
    _, first, count = np.unique(comp * len(landmarks) + kf_of, return_index=True, return_counts=True)
    conflicted = np.unique(comp[first[count > 1]])
    joined = (size[comp] >= 2) & ~np.isin(comp, conflicted)
    smallest = np.full(n_nodes, np.iinfo(np.int64).max, np.int64)
    np.minimum.at(smallest, comp[has], old[has])
    fresh = np.unique(comp[joined & (smallest[comp] == np.iinfo(np.int64).max)])
    smallest[fresh] = next_id + np.arange(len(fresh))
    new = np.where(joined, smallest[comp], old)
    return [new[offs[k]:offs[k + 1]].copy() for k in range(len(landmarks))], next_id + len(fresh), len(conflicted)


def link_tracks(keyframes: list[Keyframe], K: np.ndarray, hw: tuple[int, int], cfg: TrackLinkingConfig,
                next_id: Optional[int] = None) -> TrackLinks:
    """The landmark tracks of ``keyframes`` (oldest first) joined through long-range matches; the keyframes
    are not changed.

    New tracks are numbered from ``next_id`` (default: one past the largest id in ``keyframes``).
    The statistics: ``pairs`` matched, ``matches`` kept, ``conflicts`` (components left unjoined) and
    ``mean_length`` (observations per track after).
    """
    n = len(keyframes)
    landmarks = [landmarks_of(kf) for kf in keyframes]
    if next_id is None:
        next_id = 1 + max((int(lm.max()) for lm in landmarks if len(lm)), default=-1)
    matches = []
    for j in range(n):
        for i in range(max(0, j - cfg.max_gap), j - cfg.min_gap + 1):
            if keyframes[i].feats.kind == keyframes[j].feats.kind:
                matches.append((i, j, pair_matches(keyframes[i], keyframes[j], K, hw, cfg)))
    new, next_id, conflicts = join_tracks(landmarks, matches, next_id)
    ids = np.concatenate(new + [np.zeros(0, np.int64)])
    _, length = np.unique(ids[ids >= 0], return_counts=True)
    stats = {"pairs": len(matches), "matches": int(sum(len(p) for _, _, p in matches)), "conflicts": conflicts,
             "mean_length": float(length.mean()) if len(length) else 0.0}
    return TrackLinks({kf.kf_id: lm for kf, lm in zip(keyframes, new)}, int(next_id), stats)

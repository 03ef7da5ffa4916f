"""What a bundle adjustment changes in its keyframes, as data: the optimisers compute an :class:`Adjustment`,
the session's keyframe store applies it (slam.tracking.store.KeyframeStore.apply). One writer of the keyframes'
mutable state, as DROID-SLAM keeps one owner of its map.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ..geometry_est import inv_pose, transform
from ..schema import LocalBAConfig
from ..types import Keyframe


@dataclass
class KeyframeChange:
    """One keyframe's part: the depths of its inlier observations, and its outlier observations, which leave
    their tracks (and lose their depth when ``clear_outlier_depth``: a triangulated depth the track disowns)."""

    inlier_kp: np.ndarray          # (I,) keypoint indices
    inlier_depth: np.ndarray       # (I,) depth in the keyframe's camera
    outlier_kp: np.ndarray         # (O,) keypoint indices
    clear_outlier_depth: bool


@dataclass
class Adjustment:
    """Poses of the free keyframes by id, per-keyframe changes (in the adjustment's keyframe order), the refined
    intrinsics of all of them (None: unchanged) and the statistics (slam.optim.local_ba.summarise)."""

    poses: dict[int, np.ndarray]
    changes: list[tuple[int, KeyframeChange]]
    stats: dict
    K: Optional[np.ndarray] = None
    ids: list[int] = field(default_factory=list)   # every keyframe the adjustment saw, oldest first


def compute(keyframes: list[Keyframe], held: np.ndarray, poses: list[np.ndarray], cam: np.ndarray, kp: np.ndarray,
            pidx: np.ndarray, pts: np.ndarray, err: np.ndarray, cfg: LocalBAConfig, stats: dict) -> Adjustment:
    """The adjustment of ``keyframes`` (their adjusted ``poses``, ``held`` flags, observations ``cam``/``kp``/``pidx``
    of points ``pts`` with reprojection errors ``err``): free poses, inlier depths, outliers."""
    inlier = err < cfg.max_error_px
    changes = []
    for c, kf in enumerate(keyframes):
        sel = cam == c
        z = transform(inv_pose(poses[c]), pts[pidx[sel]])[:, 2]
        good = inlier[sel] & (z > 0) & (z < cfg.max_depth)
        changes.append((kf.kf_id, KeyframeChange(kp[sel][good], z[good], kp[sel][~inlier[sel]],
                                                 not held[c] and kf.feats.depth is None)))
    free = {kf.kf_id: np.asarray(T, np.float64) for kf, T, h in zip(keyframes, poses, held) if not h}
    return Adjustment(poses=free, changes=changes, stats=stats, ids=[kf.kf_id for kf in keyframes])


def apply_to(adj: Adjustment, keyframes: dict[int, Keyframe]) -> None:
    """Write ``adj`` into ``keyframes`` (by id). Production code calls it through the keyframe store only."""
    from .local_ba import ensure_landmarks

    for kf_id, T in adj.poses.items():
        keyframes[kf_id].T_world_cam = T
    for kf_id, ch in adj.changes:
        kf = keyframes[kf_id]
        if kf.feats.kp_depth is None:
            kf.feats.kp_depth = np.full(len(kf.feats), np.nan, np.float32)
        kf.feats.kp_depth[ch.inlier_kp] = ch.inlier_depth
        ensure_landmarks(kf)[ch.outlier_kp] = -1
        if ch.clear_outlier_depth:
            kf.feats.kp_depth[ch.outlier_kp] = np.nan
    if adj.K is not None:
        for kf_id in adj.ids:
            keyframes[kf_id].K = adj.K.copy()


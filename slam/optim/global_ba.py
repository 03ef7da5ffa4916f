"""Global bundle adjustment at the end of a run: every live keyframe and every landmark track at once,
with the pose graph's closures as relative-pose factors.

Why: the sliding window fixes each new keyframe's scale against its last few predecessors, so a
monocular run still accumulates scale drift, and an SE(3) pose graph cannot undo it (a loop
closure only pulls the ends together). Adjusting all keyframes against all their observations
spreads the error over the whole run; with the closures in the same problem the points are free to
take up a gradual change of scale along the loop, which is what a Sim(3) graph would do.

Pose-graph edges between keyframes that share enough tracks are left out: the reprojections of
those tracks hold the same information, and counting it twice would pin the drifted scale.
Keyframes with few shared tracks (tracking loss, PoseNet links) keep their edges, so every pose
stays constrained. Closures and two-view rotation factors (slam.optim.rotation_factors) are always kept.
``held`` consecutive live keyframes (the first ones, or ``held_at`` into the run) and every reference
keyframe stay where the pose graph put them (gauge and scale).
"""
from __future__ import annotations

from dataclasses import replace
from typing import Optional

import numpy as np

from ..schema import GlobalBAConfig
from ..types import Keyframe
from .adjustment import Adjustment, compute
from .local_ba import LocalBAConfig, bundle_adjust, gather_tracks, observation_errors, summarise


def held_start(n_keyframes: int, cfg: GlobalBAConfig) -> int:
    """Index of the first held keyframe of a run of ``n_keyframes``: ``held_at`` of the way in, so that
    all ``held`` fit.

    Why not always the first: they are held at the poses tracking gave them, and at the slow start of
    a drive those carry the least parallax; with rotation factors (slam.optim.rotation_factors) the first
    turn of KITTI 07 then came out short, and holding keyframes later in the run shrank that error
    (docs/experiments.md)."""
    if not 0.0 <= cfg.held_at <= 1.0:
        raise ValueError(f"global_ba.held_at must be in [0, 1], got {cfg.held_at}")
    return int(min(int(cfg.held_at * n_keyframes), max(0, n_keyframes - max(1, cfg.held))))


def shared_tracks(keyframes: list[Keyframe]) -> dict[tuple[int, int], int]:
    """Number of landmark tracks each pair of keyframes (by id, smaller first) observes in common."""
    ids = [np.unique(kf.landmarks[kf.landmarks >= 0]) if kf.landmarks is not None else np.zeros(0, np.int64)
           for kf in keyframes]
    out = {}
    for a in range(len(keyframes)):
        for b in range(a + 1, len(keyframes)):
            n = int(np.intersect1d(ids[a], ids[b], assume_unique=True).size)
            if n:
                out[(keyframes[a].kf_id, keyframes[b].kf_id)] = n
    return out


def adjust_all(keyframes: list[Keyframe], K: np.ndarray, factors: list[tuple], anchors: dict[int, np.ndarray],
               cfg: GlobalBAConfig, ba: LocalBAConfig) -> Optional[Adjustment]:
    """Adjust ``keyframes`` (the live run, oldest first): the :class:`~slam.optim.adjustment.Adjustment` for the
    keyframe store to apply, its statistics in ``stats`` (None if skipped). The keyframes are not changed.

    Args:
        keyframes: live keyframes (the adjustment holds their new poses, ``kp_depth`` and track outliers).
        K: (3, 3) intrinsics at working resolution.
        factors: the pose graph's ``(kind, i, j, T_i_j, noise)`` (:meth:`PoseGraph.relative_factors`).
        anchors: poses of keyframes that are held and observe nothing here (reference session).
        cfg, ba: this stage's config and the bundle-adjustment one (kernel, sigma, outlier gate).
    """
    if not cfg.applies(len(keyframes)):
        return None
    tracks = gather_tracks(keyframes, K, ba.max_depth)
    if tracks is None:
        return None
    cam, kp, pidx, uv, pts = tracks
    index = {kf.kf_id: c for c, kf in enumerate(keyframes)}
    held_only = [k for k in anchors if k not in index]
    index.update({k: len(keyframes) + a for a, k in enumerate(held_only)})
    poses0 = [np.asarray(kf.T_world_cam, np.float64) for kf in keyframes] + \
             [np.asarray(anchors[k], np.float64) for k in held_only]
    held = np.zeros(len(poses0), bool)
    first = held_start(len(keyframes), cfg)
    held[first:first + max(1, cfg.held)] = True
    held[len(keyframes):] = True
    shared = shared_tracks(keyframes)
    between = [(index[i], index[j], T, noise) for kind, i, j, T, noise in factors
               if i in index and j in index and not (held[index[i]] and held[index[j]])
               and (kind in ("loop", "cross_session", "rotation") or shared.get((min(i, j), max(i, j)), 0) < cfg.min_shared)]
    before = observation_errors(poses0, K, cam, pidx, uv, pts)
    run = replace(ba, iterations=cfg.iterations)
    poses, pts_ba, err, K_ba = bundle_adjust(poses0, K, cam, pidx, uv, pts, held, run, between=between,
                                             refine_focal=cfg.refine_focal)
    n = len(keyframes)
    stats = summarise(before, err, len(pts), ba)
    stats["edges"] = len(between)
    adj = compute(keyframes, held[:n], poses[:n], cam, kp, pidx, pts_ba, err, ba, stats)
    if cfg.refine_focal:
        adj.K = K_ba.copy()
        stats["focal_before"], stats["focal_after"] = float(K[0, 0]), float(K_ba[0, 0])
    return adj

"""Does PoseNet read the motion of a pair, or the look of the scene? Scores of predicted relative poses.

A PoseNet that predicts from what the scene looks like (forward at a constant speed, a turn's rotation from the
look of an intersection) gives a pair and its reverse the same transform, and a turn a rotation that need not
follow the turn's direction. Both show here, against the true relative poses.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

TURN_DEG = 1.0  # pairs whose true rotation exceeds this count for the rotation gain


def pose_scores(T: np.ndarray, T_rev: np.ndarray, T_true: np.ndarray) -> dict:
    """Scores of PoseNet's (N, 4, 4) ``T`` = PoseNet(a, b) and ``T_rev`` = PoseNet(b, a) against the true T_b_a.

    Returns:
        ``pose_rotation_gain``: over the pairs whose true rotation exceeds ``TURN_DEG``, the median of the predicted
        rotation vector projected on the true one, over the true one's length (1: right; 0: no rotation; negative:
        the wrong way); None without such pairs. ``pose_turning_pairs``: how many pairs that was.
        ``pose_cycle_ratio``: median over the pairs of the translation of ``T_rev @ T`` over that of ``T``
        (0: the reverse inverts the pair; 2: the same motion both ways, a pose read off the scene).
    """
    T, T_rev, T_true = (np.asarray(x, dtype=np.float64) for x in (T, T_rev, T_true))
    if not (T.shape == T_rev.shape == T_true.shape) or T.shape[1:] != (4, 4):
        raise ValueError(f"pose_scores: T {T.shape}, T_rev {T_rev.shape} and T_true {T_true.shape} must be (N, 4, 4)")
    rv = Rotation.from_matrix(T[:, :3, :3]).as_rotvec()
    rv_true = Rotation.from_matrix(T_true[:, :3, :3]).as_rotvec()
    size = np.linalg.norm(rv_true, axis=1)
    turning = size > np.radians(TURN_DEG)
    gain = (rv[turning] * rv_true[turning]).sum(1) / size[turning] ** 2
    cycle = T_rev @ T
    ratio = np.linalg.norm(cycle[:, :3, 3], axis=1) / np.maximum(np.linalg.norm(T[:, :3, 3], axis=1), 1e-12)
    return {"pose_rotation_gain": float(np.median(gain)) if turning.any() else None,
            "pose_turning_pairs": int(turning.sum()), "pose_cycle_ratio": float(np.median(ratio))}
